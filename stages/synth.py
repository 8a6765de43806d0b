"""Stage ``synth``: render the built-in synthetic scene (scenes whose TOML has a ``[synth]`` table).

The engine adds this stage when the scene TOML has ``[synth]`` and feeds its ``scene`` folder to
every stage that reads the scene, so the synthesised scene is cached like any other artifact.
"""

from dataclasses import dataclass

from gscd.engine import Ctx, InputError, stage
from gscd.scene.synth import SCENARIOS, synthesize


@dataclass
class SynthParams:
    seed: int = 0
    """Seed of everything random: objects, placement, textures, camera paths."""
    scenario: str = "mix"
    """mix (one moved, one removed, one inserted) | swap | multi_move | insert_only."""
    views_pre: int = 60
    """Number of pre-change views (orbits around the table)."""
    views_post: int = 8
    """Number of post-change views; even index = detection view, odd = evaluation view."""
    width: int = 320
    """Image width in pixels."""
    height: int = 240
    """Image height in pixels."""


@stage(name="synth", version="1", params=SynthParams, inputs={}, outputs={"scene": "dir"})
def synth(ctx: Ctx, params: SynthParams) -> dict:
    if params.scenario not in SCENARIOS:
        raise InputError(f"synth.scenario: {params.scenario!r} is not one of {list(SCENARIOS)}")
    if params.views_pre < 1 or params.views_post < 1:
        raise InputError(f"synth.views_pre/views_post: got {params.views_pre}/{params.views_post}; expected >= 1")
    if params.width < 16 or params.height < 16:
        raise InputError(f"synth.width/height: got {params.width}x{params.height}; expected >= 16 each")
    out = ctx.out_dir("scene")
    ctx.log(f"synthesising {params.scenario} scene (seed {params.seed}): {params.views_pre} pre + "
            f"{params.views_post} post views at {params.width}x{params.height}")
    synthesize(out, seed=params.seed, scenario=params.scenario, views_pre=params.views_pre,
               views_post=params.views_post, size=(params.width, params.height))
    return {"scene": None}
