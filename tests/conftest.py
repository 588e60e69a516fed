import numpy as np
import pytest


@pytest.fixture(scope="session")
def scenes():
    """Six synthetic camera scenes that no shipped model was trained on (seed 4242)."""
    from fgam.synth import render_scene, scene_rng

    return [render_scene(scene_rng(4242, i)) for i in range(6)]


@pytest.fixture(scope="session")
def localizer():
    """The bundled model."""
    from fgam.localizer import Localizer

    return Localizer.load()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
