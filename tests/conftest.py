import os

os.environ.setdefault("MUJOCO_GL", "egl")


import pytest  # noqa: E402


class ExplodingPolicy:
    """A policy whose every step raises: what a crash in the controller looks like."""

    n_modules = 0

    def reset(self):
        pass

    def step(self, *args):
        raise FloatingPointError("boom")


@pytest.fixture
def exploding_policy():
    return ExplodingPolicy()
