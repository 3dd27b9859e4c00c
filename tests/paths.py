"""Where the tests find the authors' 74 obstacle-avoidance demonstrations: ../shared/data/obstacle_avoidance beside
the checkout (as in CI), or the folder named by MPDIFF_OA_DATA. The data are never copied into the repository.

Without them the tests that read them skip (`needs_oa`) and say how to get them; the rest of the suite runs."""

import os
from pathlib import Path

import pytest

OA = Path(os.environ.get("MPDIFF_OA_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" /
                         "obstacle_avoidance"))
HOW = ("the authors' obstacle-avoidance demonstrations are not at {}: copy the `data/obstacle_avoidance` folder of "
       "github.com/ScheiklP/movement-primitive-diffusion (MIT licence) there, or set MPDIFF_OA_DATA to its path")
needs_oa = pytest.mark.skipif(not OA.is_dir(), reason=HOW.format(OA))
