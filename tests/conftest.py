import pytest

from ovmm.bootstrap import prepare_process

prepare_process()  # the rendering backend, then the text stack, before any test renders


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
