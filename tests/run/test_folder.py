"""The run folder: config.json round trip, safe checkpoint loading, clear errors."""

import json
import pickle
from pathlib import Path

import pytest
import torch

from xavatar.errors import XAvatarError
from xavatar.run import (
    BodySpec,
    RunRecord,
    load_checkpoint,
    prepare_run_dir,
    read_run_record,
    save_checkpoint,
    write_run_record,
)


class _WritesAFile:
    """Unpickling this would create ``target`` (what a malicious checkpoint could do)."""

    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self):
        return (Path.write_text, (self.target, "pwned"))


def _record() -> RunRecord:
    return RunRecord("xavatar", {"train": {"steps": 3}}, "/data/s", BodySpec("anny", None, [0.5]),
                     seed=4)  # fmt: skip


def test_record_round_trips_with_version(tmp_path):
    write_run_record(tmp_path, _record())
    back = read_run_record(tmp_path)
    assert back.method == "xavatar" and back.seed == 4 and back.body.shape == [0.5]
    assert back.config == {"train": {"steps": 3}} and back.version and back.format
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temp file


BAD_CONFIGS = [
    ("{not json", "not readable JSON"),
    ('{"format": "xavatar-run/1"}', "unknown run format"),
    ('{"format": "xavatar-run/2"}', "not a valid run"),
]


@pytest.mark.parametrize(("text", "needle"), BAD_CONFIGS)
def test_bad_config_json_is_one_line(tmp_path, text, needle):
    (tmp_path / "config.json").write_text(text)
    with pytest.raises(XAvatarError, match=needle) as exc:
        read_run_record(tmp_path)
    assert "\n" not in str(exc.value)
    with pytest.raises(XAvatarError, match="not a run folder"):
        read_run_record(tmp_path / "missing")


def test_checkpoint_round_trip_and_atomic_write(tmp_path):
    state = {"model": {"w": torch.arange(3.0)}, "step": 7, "numpy_rng": json.dumps({"a": 2**100})}
    save_checkpoint(tmp_path, state)
    back = load_checkpoint(tmp_path)
    assert back["step"] == 7 and torch.equal(back["model"]["w"], torch.arange(3.0))
    assert json.loads(back["numpy_rng"])["a"] == 2**100
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["last.pt"]


def test_a_malicious_checkpoint_is_refused_and_runs_nothing(tmp_path):
    target = tmp_path / "pwned.txt"
    (tmp_path / "checkpoints").mkdir()
    torch.save({"model": {}, "step": 1, "payload": _WritesAFile(target)},
               tmp_path / "checkpoints" / "last.pt")  # fmt: skip
    with pytest.raises(XAvatarError, match="refused for safety") as exc:
        load_checkpoint(tmp_path)
    assert not target.exists() and "\n" not in str(exc.value)
    # a plain pickle (not a torch zip file) with the same payload: refused as well
    with open(tmp_path / "checkpoints" / "last.pt", "wb") as f:
        pickle.dump({"payload": _WritesAFile(target)}, f)
    with pytest.raises(XAvatarError):
        load_checkpoint(tmp_path)
    assert not target.exists()


def test_truncated_checkpoint_is_one_line(tmp_path):
    save_checkpoint(tmp_path, {"model": {"w": torch.zeros(1000)}, "step": 1})
    path = tmp_path / "checkpoints" / "last.pt"
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(XAvatarError, match="truncated or corrupt") as exc:
        load_checkpoint(tmp_path)
    assert "\n" not in str(exc.value)


def test_prepare_run_dir(tmp_path):
    assert prepare_run_dir(tmp_path / "new") == tmp_path / "new"
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep")
    with pytest.raises(XAvatarError, match="not empty"):
        prepare_run_dir(tmp_path / "full")
    prepare_run_dir(tmp_path / "full", force=True)  # allowed; nothing deleted by the check
    assert (tmp_path / "full" / "x").read_text() == "keep"
    with pytest.raises(XAvatarError, match="no checkpoints/last.pt"):
        prepare_run_dir(tmp_path / "full", resume=True)
