"""Shared fixtures: the repository's release binaries and test patients.

The test patients are made here, not taken from the paper: a growth-restricted fetus
(placental resistance raised, placental compliance lowered, brain sparing — cerebral
resistance lowered) and a seeded random fetus with every parameter moved by up to ±15%.
"""

from __future__ import annotations

import os
import pathlib
import random

import pytest

import fetalfarm as ff

REPO = pathlib.Path(__file__).resolve().parents[2]


def _binary(name: str) -> pathlib.Path:
    env = os.environ.get(f"FETALFARM_{name.upper().replace('-', '_')}_BIN")
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    path = pathlib.Path(env) if env else target / "release" / name
    if not path.exists():
        pytest.fail(
            f"{path} is missing: build it first "
            "(cargo build --release -p fetalfarm-coordinator -p fetalfarm-worker)"
        )
    return path


@pytest.fixture(scope="session")
def fetalfarm_bin() -> pathlib.Path:
    return _binary("fetalfarm")


@pytest.fixture(scope="session")
def worker_bin() -> pathlib.Path:
    return _binary("fetalfarm-worker")


def growth_restricted() -> dict:
    """A growth-restricted fetus: placental resistance ×2.2, placental compliance ×0.7,
    cerebral resistance ×0.8 (brain sparing), ductus venosus resistance ×1.3."""
    ref = ff.reference()
    return {
        "R_PLAC": ref["R_PLAC"] * 2.2,
        "C_PLAC": ref["C_PLAC"] * 0.7,
        "R_BR": ref["R_BR"] * 0.8,
        "R_DV": ref["R_DV"] * 1.3,
    }


def random_fetus(seed: int, spread: float = 0.15) -> dict:
    """Every parameter of the reference fetus times a seeded factor in [1−spread, 1+spread]."""
    rng = random.Random(seed)
    return {k: v * (1.0 + rng.uniform(-spread, spread)) for k, v in ff.reference().items()}


@pytest.fixture
def gr_fetus() -> dict:
    return growth_restricted()
