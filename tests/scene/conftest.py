import shutil

import pytest
import torch

from gscd.scene.synth import synthesize

torch.set_num_threads(1)

TINY = dict(seed=3, scenario="mix", views_pre=6, views_post=4, size=(80, 60))


@pytest.fixture(scope="session")
def tiny_args():
    return dict(TINY)


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    """A 6 pre + 4 post view, 80x60 synthetic scene (about a second to render)."""
    return synthesize(tmp_path_factory.mktemp("synth") / "scene", **TINY)


@pytest.fixture
def scene_copy(tiny_scene, tmp_path):
    """A writable copy of the tiny scene (for corrupting)."""
    dst = tmp_path / "scene"
    shutil.copytree(tiny_scene, dst)
    return dst
