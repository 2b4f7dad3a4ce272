"""The JSON-lines logs: a torn last line (a kill during a write) is skipped, dropped on
resume and replaced by the next append; other damage is a one-line error."""
import json

import pytest

from fsrnn_jax import jsonl


def test_torn_last_metrics_line_is_skipped_and_dropped(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    for e in (1, 2, 3):
        jsonl.append(path, {"epoch": e, "loss": 1.0 / e})
    with open(path, "a") as f:
        f.write('{"epoch": 4, "lo')  # a write cut short
    assert [r["epoch"] for r in jsonl.read(path)] == [1, 2, 3]
    msg = jsonl.truncate_after_epoch(path, 2)
    assert msg.startswith(path) and "torn last line" in msg and "\n" not in msg
    assert open(path).read() == "".join(
        json.dumps({"epoch": e, "loss": 1.0 / e}) + "\n" for e in (1, 2))
    assert jsonl.truncate_after_epoch(path, 2) is None
    with open(path, "a") as f:
        f.write('{"epoch": 3, "lo')  # cut short again; the next append replaces it
    jsonl.append(path, {"epoch": 3, "loss": 0.5})
    assert [r["epoch"] for r in jsonl.read(path)] == [1, 2, 3]
    assert open(path).read().endswith('}\n{"epoch": 3, "loss": 0.5}\n')
    jsonl.truncate_after_epoch(path, 2)
    with open(path, "a") as f:
        f.write('{"epoch": 3, "lo\n{"epoch": 4}\n')  # damage that is not a torn last line
    with pytest.raises(ValueError, match=r"metrics.jsonl: line 3 is not valid JSON"):
        jsonl.read(path)
