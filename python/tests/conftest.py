import os
import pathlib

import pytest

FIXTURES = pathlib.Path(__file__).parent / "fixtures"
ROOT = pathlib.Path(__file__).resolve().parents[2]


def shared_data() -> pathlib.Path:
    """The WOMD and AV2 samples: SCENEMOTION_SHARED_DATA, else ../shared/data beside the
    repository (the same rule as the Rust tests)."""
    return pathlib.Path(os.environ.get("SCENEMOTION_SHARED_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture
def womd_sample() -> pathlib.Path:
    path = shared_data() / "womd" / "motion_data_one_scenario.tfrecord"
    if not path.is_file():
        if os.environ.get("SCENEMOTION_REQUIRE_ALL", "0") not in ("", "0"):
            pytest.fail(f"{path} is missing: set SCENEMOTION_SHARED_DATA to the folder of the samples")
        pytest.skip(f"{path} is missing")
    return path
