import pytest

from services.sim.config import SimConfig


def small_config(seed: int = 3, stage: float = 0.65, **field) -> SimConfig:
    """A short three-row field: quick to build, still crowded enough for overlaps."""
    f = {"length_m": 5.0, "rows": 3, "stage": stage, "soil_texture_mm": 4.0, **field}
    return SimConfig.model_validate({"seed": seed, "field": f})


@pytest.fixture(scope="session")
def small_sim():
    from services.sim.sim import FieldSim

    return FieldSim(small_config())
