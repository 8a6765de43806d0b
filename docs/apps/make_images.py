"""Regenerates docs/img/app_update.png and docs/img/app_reset_plan.png (run from the repo root:
.venv/bin/python docs/apps/make_images.py; ~15 s on one core)."""
import sys, numpy as np, cv2, torch
sys.path.insert(0, "tests/apps")
torch.set_num_threads(1)
from test_update import _toy, _render, W, H, _gaussians
from test_reset_plan import _case, _apply
from gscd.apps.update import UpdateParams, edit_model, reveal_candidates, duplicate, optimise_new, concat
from gscd.apps.reset_plan import build_reset_plan

# --- update picture: pre-change model | updated | ground truth at an evaluation view
t = _toy()
targets, _, _ = _render(t["post"], t["w2cs"], t["Ks"]); targets = targets.clamp(0, 1)
edited, _ = edit_model(t["pre"], [t["obj"]], t["dT"][None])
dup = reveal_candidates(t["pre"].means.numpy(), [t["cube"]], 0.3, t["obj"])
res = optimise_new(edited, duplicate(t["pre"], dup), targets[:4], t["w2cs"][:4], t["Ks"][:4], W, H, 1.0,
                   UpdateParams(iterations=60, refine_every=20, backend="cpu"))
up = concat(edited, res.new)
v = [4]
tiles = [_render(g, t["w2cs"][v], t["Ks"][v])[0][0].clamp(0, 1).numpy() for g in (t["pre"], up, t["post"])]
tiles = [cv2.resize((x * 255).astype(np.uint8)[..., ::-1], (W * 5, H * 5), interpolation=cv2.INTER_NEAREST) for x in tiles]
for x, label in zip(tiles, ("pre-change model", "updated", "ground truth")):
    cv2.putText(x, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
cv2.imwrite("docs/img/app_update.png", np.concatenate(tiles, 1))

# --- reset-plan picture: top view (input frame) of pre (green) / post (red) points, pick -> place
norm, N, objs, gt = _case(2)
plan = build_reset_plan(objs, norm)
S, img = 400, np.full((400, 400, 3), 255, np.uint8)
pts = np.concatenate([gt["pre_in"], gt["post_in"]])
lo, hi = pts[:, :2].min(0) - 0.05, pts[:, :2].max(0) + 0.05
sc = (S - 20) / (hi - lo).max()
px = lambda p: tuple(int(c) for c in (10 + (p[:2] - lo) * sc))
for p in gt["pre_in"]: cv2.circle(img, px(p), 1, (60, 160, 60), -1)
for p in gt["post_in"]: cv2.circle(img, px(p), 1, (60, 60, 200), -1)
carried = _apply(plan[0].pick_to_place, gt["post_in"])
for p in carried[::10]: cv2.circle(img, px(p), 3, (0, 0, 0), 1)
cv2.arrowedLine(img, px(plan[0].pick[:3, 3]), px(plan[0].place[:3, 3]), (200, 100, 0), 2, tipLength=0.05)
for txt, y, col in (("post (red): pick here", 20, (60, 60, 200)), ("pre (green): place here", 40, (60, 160, 60)),
                    ("circles: post points carried by pick->place", 60, (0, 0, 0))):
    cv2.putText(img, txt, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)
cv2.imwrite("docs/img/app_reset_plan.png", img)
