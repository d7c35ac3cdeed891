"""The `.[tb]` extra: with tensorboardX installed a run's metrics lines become TensorBoard
scalars in tb/ (read back from the event file); without it there is no writer and no error."""
import os
import struct

import pytest

from experiments import rundir, training

LINES = [{"frames": 0, "seed": 3, "chunk": 0, "eval_success": 0.0, "eval_return": 1.5, "train_return": None},
         {"frames": 2048, "seed": 3, "chunk": 1, "eval_success": 0.25, "eval_return": 7.25, "updates": 64,
          "critic_loss": 0.125}]


def read_scalars(directory: str) -> dict:
    """tag -> [(step, value)] of every scalar in the directory's event files (TFRecord framing:
    length, its CRC, an Event proto, its CRC)."""
    from tensorboardX.proto import event_pb2
    out = {}
    for name in sorted(os.listdir(directory)):
        assert name.startswith("events.out.tfevents."), name
        with open(os.path.join(directory, name), "rb") as fh:
            data = fh.read()
        at = 0
        while at < len(data):
            (n,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + n])
            at += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, round(v.simple_value, 6)))
    return out


def test_tb_writer_writes_the_float_metrics_as_scalars(tmp_path):
    pytest.importorskip("tensorboardX", reason="the .[tb] extra is not installed")
    tb = training.tb_writer(str(tmp_path / "tb"), log=pytest.fail)
    assert type(tb).__module__.startswith("tensorboardX")
    training.tb_scalars(tb, LINES)
    tb.close()
    assert read_scalars(str(tmp_path / "tb")) == {
        "seed3/eval_success": [(0, 0.0), (2048, 0.25)],
        "seed3/eval_return": [(0, 1.5), (2048, 7.25)],
        "seed3/critic_loss": [(2048, 0.125)]}            # ints (frames, chunk, updates) and nulls are not scalars


def test_tb_writer_is_none_without_a_writer_package(tmp_path, monkeypatch):
    monkeypatch.setattr(rundir, "TB_MODULES", ("no_such_tb_writer", "no_such_pkg.utils.tensorboard"))
    logged = []
    assert training.tb_writer(str(tmp_path / "tb"), log=logged.append) is None
    assert logged == [] and not (tmp_path / "tb").exists()


def test_tb_writer_logs_an_installed_writer_that_fails(tmp_path, monkeypatch):
    pytest.importorskip("tensorboardX", reason="the .[tb] extra is not installed")
    import tensorboardX

    def broken(path):
        raise TypeError("Descriptors cannot be created directly")
    monkeypatch.setattr(tensorboardX, "SummaryWriter", broken)
    monkeypatch.setattr(rundir, "TB_MODULES", ("tensorboardX",))
    logged = []
    assert training.tb_writer(str(tmp_path / "tb"), log=logged.append) is None
    assert logged == ["warning: tensorboardX is installed but its SummaryWriter failed (TypeError: "
                      "Descriptors cannot be created directly); no tb/ from it"]
