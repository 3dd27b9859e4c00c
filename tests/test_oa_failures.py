"""benchmarks/oa_failures.py: which obstacle an episode touched (row 2 by side) and its route to row 2."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("oa_failures", ROOT / "benchmarks" / "oa_failures.py")
oa_failures = importlib.util.module_from_spec(spec)
spec.loader.exec_module(oa_failures)


@pytest.mark.parametrize(("end_mm", "name"), [
    ((500.0, -135.0), "l1_mid"),  # below the row-1 cylinder (x 500, y -100, r 30)
    ((455.0, 80.0), "l2_top inner"),  # on l2_top's (x 425) side facing the gap at x 500
    ((390.0, 80.0), "l2_top outer"),
    ((545.0, 75.0), "l2_bot inner"),  # l2_bot at x 575
    ((612.0, 85.0), "l2_bot outer"),
    ((500.0, 225.0), "l3_mid"),
])
def test_a_contact_is_named_by_its_nearest_obstacle_and_row_twos_side(end_mm: tuple, name: str) -> None:
    assert oa_failures.contact_obstacle(np.array(end_mm)) == name


def test_the_route_is_the_x_bin_where_the_path_first_reaches_the_approach_line(tmp_path: Path) -> None:
    up = np.linspace(-280.0, 100.0, 20)
    paths = {
        "ep_0000": np.stack([np.full(20, 300.0), up], 1),  # wide left
        "ep_0001": np.stack([np.linspace(525.0, 544.0, 20), up], 1),  # y 20 mm at sample 15: x 540, the gap
        "ep_0002": np.stack([np.full(5, 525.0), np.linspace(-280.0, -150.0, 5)], 1),  # stopped before the line
    }
    assert oa_failures.approach_route(paths["ep_0000"]) == "wide left"
    assert oa_failures.approach_route(paths["ep_0001"]) == "gap"
    assert oa_failures.approach_route(paths["ep_0002"]) is None
    np.savez(tmp_path / "r.paths.npz", **paths)
    (tmp_path / "r.json").write_text(json.dumps({"task": "oa", "files": {"episodes": "r.episodes.jsonl",
                                                                          "paths": "r.paths.npz"}}))
    episodes = [{"index": 0, "success": True, "contact": False}, {"index": 1, "success": True, "contact": False},
                {"index": 2, "success": False, "contact": True}]
    (tmp_path / "r.episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    s = oa_failures.summarise(tmp_path / "r.json")
    assert s["successes"] == 2 and s["episodes"] == 3 and s["contacts"] == {"l1_mid": 1}
    assert s["routes"] == {"wide left": 1, "undecided left": 0, "gap": 1, "undecided right": 0, "wide right": 0}


def test_a_result_of_another_task_is_refused_in_one_line(tmp_path: Path, capsys, monkeypatch) -> None:
    (tmp_path / "btm.json").write_text(json.dumps({"task": "btm"}))
    monkeypatch.setattr("sys.argv", ["oa_failures.py", str(tmp_path / "btm.json")])
    with pytest.raises(SystemExit) as stop:
        oa_failures.main()
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and "not an OA result" in err[0] and "'btm'" in err[0], err
