"""Shared, session-scoped fixtures: a couple of expert demos and their training set, made once per test run."""

import pytest

DEMO_ENV = "PhoneOnBase-v1"
CAMERA_SIZE = 48  # small renders keep replay, conversion and evaluation fast


@pytest.fixture(scope="session")
def phone_demos(tmp_path_factory):
    """(h5, json) of 2 successful PhoneOnBase-v1 demos recorded by `demos generate`."""
    from ms_imagine.demos import generate as G

    root = tmp_path_factory.mktemp("demos")
    rc = G.main(G.Args(env_id=DEMO_ENV, num_demos=2, seed=0, output_dir=str(root), camera_size=CAMERA_SIZE, quiet=True))
    assert rc == 0
    return G.output_paths(str(root), DEMO_ENV)


@pytest.fixture(scope="session")
def phone_training_set(phone_demos, tmp_path_factory):
    from ms_imagine.demos import convert as C

    out = tmp_path_factory.mktemp("train") / "phone.h5"
    C.convert([str(phone_demos[0])], str(out), camera_size=CAMERA_SIZE, quiet=True)
    return out
