import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED_DATA = ROOT.parent / "shared" / "data"
SEVEN_SCENES = SHARED_DATA / "7scenes_redkitchen_seq01"
RIO10_META = SHARED_DATA / "rio10"

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def seven_scenes_dir() -> Path:
    if not (SEVEN_SCENES / "camera-intrinsics.txt").exists():
        pytest.skip(f"real 7-Scenes data not found at ../shared/data/7scenes_redkitchen_seq01")
    return SEVEN_SCENES


@pytest.fixture
def rio10_meta_dir() -> Path:
    if not (RIO10_META / "metadata.json").exists():
        pytest.skip("RIO-10 metadata not found at ../shared/data/rio10")
    return RIO10_META
