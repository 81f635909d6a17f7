import pytest  # noqa: I001  (ovmm before the text stack before any render)

import ovmm  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)
import nav.retrieval  # noqa: F401  (the text stack before any render: triton crashes after EGL)


@pytest.fixture(scope="session")
def env_cache():
    """One environment per (layout, style) for the whole session: building one takes ~1 s."""
    from ovmm.world.env import make_env

    envs = {}

    def get(layout, style=0):
        key = (layout, style)
        if key not in envs:
            envs[key] = make_env(layout, style)
        env = envs[key]
        env.reset()
        return env

    yield get
    for env in envs.values():
        env.close()
