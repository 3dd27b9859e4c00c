"""Where the tests find the authors' obstacle-avoidance demonstrations: ../shared beside the checkout (as in CI),
or the folder named by MPDIFF_OA_DATA. The data are never copied into the repository."""

import os
from pathlib import Path

OA = Path(os.environ.get("MPDIFF_OA_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" /
                         "obstacle_avoidance"))
if not OA.is_dir():
    raise RuntimeError(f"{OA}: the obstacle-avoidance demonstrations are missing; the tests expect ../shared beside "
                       "the checkout (or set MPDIFF_OA_DATA)")
