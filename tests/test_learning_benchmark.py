"""benchmarks/learning.py's run folders: one per override list."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

spec = importlib.util.spec_from_file_location("learning", ROOT / "benchmarks" / "learning.py")
learning = importlib.util.module_from_spec(spec)
spec.loader.exec_module(learning)


def test_override_lists_that_share_a_long_prefix_get_different_folders() -> None:
    recipe = ["--backbone=transformer", "--optim.lr=5e-4", "--net.memory_norm=true", "--condition_on_init=false",
              "--train.grad_clip=1.0", "--net.dropout_attn=0.0", "--data.pad_start=2", "--data.pad_end=11"]
    names = {learning.tag(recipe), learning.tag(recipe[:-1]), learning.tag(recipe[:-2])}
    assert len(names) == 3 and all(len(n) <= 120 for n in names)
    assert learning.tag(["--net.causal=false"]) == "net.causal=false"  # short lists keep their readable name


def test_a_seed_line_names_success_modes_and_motion_relative_to_the_demonstrations() -> None:
    result = {"successes": 76, "episodes": 100, "success_rate": 0.76, "success_interval": [0.67, 0.83],
              "checkpoint": "best", "training_steps": 18000,
              "task_metrics": {"mode_entropy": 0.7205, "distinct_modes": 16},
              "relative_to_demos": {"instrument_energy": 0.574, "true_jerk": 0.4639, "chunk_join_velocity_jump": None}}
    assert learning.line(2, result) == ("seed 2: 76/100 = 76% (67%-83%), best = step 18000, mode entropy 0.72, "
                                        "16 modes; energy 0.57x, true jerk 0.46x the demonstrations'")
    del result["task_metrics"], result["relative_to_demos"]
    assert learning.line(0, result) == "seed 0: 76/100 = 76% (67%-83%), best = step 18000"
