"""Two runs of one design compared member by member (hand-computed cases)."""
import numpy as np
import pytest

from fsrnn_jax import replication, stats


def run(per_member, config=None, device="cpu"):
    """A results dict: ``per_member[model]`` is the [2 sets, 2 seeds] final success."""
    cfg = config or {"demo_sets": 2, "seeds": [3, 7], "door": "d", "variants": [],
                     "ckpt_every": 10}
    rows = [{"model": m, "dist": "random", "set": d, "seed": s, "epoch": 10,
             "door_type": t, "episodes": 2, "success": v[d][i] if t == "push" else 0.0,
             "grasped": 1.0}
            for m, v in per_member.items() for d in range(2)
            for i, s in enumerate(cfg["seeds"]) for t in ("push", "pull")]
    return {"config": cfg, "rows": rows, "device": device, "date": "today",
            "tables": {"final_epoch": {m: 10 for m in per_member}}}


def test_compare_by_hand():
    a = run({"srnn": [[0.2, 0.4], [0.6, 0.8]], "fsrnn": [[0.4, 0.4], [0.8, 0.8]]})
    b = run({"srnn": [[0.8, 0.6], [0.4, 0.2]], "fsrnn": [[0.4, 0.4], [0.8, 0.8]],
             "rnn": [[0, 0], [0, 0]]},
            config={**a["config"], "variants": ["other"], "ckpt_every": 5}, device="gpu")
    c = replication.compare(a, b, ["srnn", "fsrnn", "rnn"], [("fsrnn", "srnn")])
    by = {m["model"]: m for m in c["models"]}
    assert set(by) == {"srnn", "fsrnn"}                       # rnn is absent from run a
    # push and pull pooled with equal episodes: half of each push value
    assert by["srnn"]["mean_a"] == pytest.approx(0.25)
    assert by["srnn"]["mean_b"] == pytest.approx(0.25)
    assert by["srnn"]["r"] == pytest.approx(-1.0)             # reversed order
    assert by["srnn"]["mean_abs_diff"] == pytest.approx((0.3 + 0.1 + 0.1 + 0.3) / 4)
    assert by["fsrnn"]["r"] == pytest.approx(1.0) and by["fsrnn"]["mean_abs_diff"] == 0.0
    e = c["effects"][0]
    want = stats.paired_difference(np.array([[0.1, 0.0], [0.1, 0.0]]),
                                   np.zeros((2, 2)), 10000, 0)
    assert e["run_a"]["mean"] == pytest.approx(0.05)
    assert e["run_a"]["mean"] == pytest.approx(want["mean"])
    assert c["device_a"] == "cpu" and c["device_b"] == "gpu"
    md = "\n".join(replication.markdown(c, "one", "two"))
    assert "| srnn | 0.25 | 0.25 | -1.00 | 0.20 | 4 |" in md
    assert "| fsrnn - srnn | +0.05" in md


def test_other_designs_are_refused():
    a = run({"srnn": [[0.2, 0.4], [0.6, 0.8]]})
    b = run({"srnn": [[0.2, 0.4], [0.6, 0.8]]}, config={**a["config"], "door": "other"})
    assert replication.same_design(a, b) == ["door"]
    with pytest.raises(ValueError, match="differ in door"):
        replication.compare(a, b, ["srnn"], [])
