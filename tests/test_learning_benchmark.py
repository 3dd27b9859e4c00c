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
