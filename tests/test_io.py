"""cogpose.io: the one JSON conversion and the atomic writes; cogpose.device: the one device resolver."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cogpose.errors import DeviceError
from cogpose.io import (atomic_torch_save, atomic_write_bytes, atomic_write_json, atomic_write_jsonl,
                        atomic_write_text, cut_torn_tail, open_append, to_jsonable)


def test_to_jsonable_converts_numpy_torch_and_paths():
    doc = {1: np.arange(3), "f": np.float32(0.5), "b": np.bool_(True), "t": torch.tensor([[1.0, 2.0]]),
           "s": torch.tensor(3), "p": Path("a/b"), "tup": (np.int64(4), None), "x": 1.5}  # fmt: skip
    out = to_jsonable(doc)
    assert out == {"1": [0, 1, 2], "f": 0.5, "b": True, "t": [[1.0, 2.0]], "s": 3, "p": "a/b", "tup": [4, None],
                   "x": 1.5}  # fmt: skip
    assert json.loads(json.dumps(out)) == out
    assert type(out["f"]) is float and type(out["s"]) is int


def test_atomic_writes_leave_no_temporary_files(tmp_path):
    atomic_write_json({"a": np.ones(2)}, tmp_path / "sub" / "a.json", trailing_newline=True)
    assert (tmp_path / "sub" / "a.json").read_text() == '{\n  "a": [\n    1.0,\n    1.0\n  ]\n}\n'
    atomic_write_jsonl([{"i": np.int64(1)}, {"i": 2}], tmp_path / "r.jsonl")
    assert [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()] == [{"i": 1}, {"i": 2}]
    atomic_write_text("x\n", tmp_path / "t.txt")
    atomic_torch_save({"w": torch.arange(3)}, tmp_path / "w.pt")
    assert torch.equal(torch.load(tmp_path / "w.pt")["w"], torch.arange(3))
    # a failing write leaves the old file untouched
    with pytest.raises(TypeError):
        atomic_write_bytes("not bytes", tmp_path / "t.txt")  # type: ignore[arg-type]
    assert (tmp_path / "t.txt").read_text() == "x\n"
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]


def test_resolve_device_names_the_parameter():
    from cogpose.device import resolve_device

    assert resolve_device("cpu") == torch.device("cpu") and resolve_device(torch.device("cpu")).type == "cpu"
    assert resolve_device(None).type in ("cpu", "cuda")
    with pytest.raises(DeviceError, match=r"^device meta: unsupported device type"):
        resolve_device("meta")
    with pytest.raises(DeviceError, match=r"^--device nope: unknown device"):
        resolve_device("nope", name="--device")
    if not torch.cuda.is_available():
        with pytest.raises(DeviceError, match=r"^train.device cuda: CUDA is not available"):
            resolve_device("cuda", name="train.device")


def test_cli_maps_parameter_names_to_flags():
    """Library errors name the parameter; the command line's message names the command's flag for it."""
    import argparse

    from cogpose.cli import flag_message

    p = argparse.ArgumentParser()
    p.add_argument("--models-dir")
    p.add_argument("--dataset")
    assert flag_message("dataset /x: not a directory", p) == "--dataset /x: not a directory"
    assert flag_message("models_dir /m: no models_info.json there", p) == "--models-dir /m: no models_info.json there"
    assert flag_message("limit: must be >= 1", p) == "limit: must be >= 1"  # the command has no such flag


def test_open_append_cuts_a_torn_last_line_before_appending(tmp_path):
    path = tmp_path / "j.jsonl"
    path.write_text('{"k": 0}\n{"k": 1}\n{"k": 2, "T": [0.1')  # killed mid-write
    with open_append(path) as fh:
        fh.write(json.dumps({"k": 2}) + "\n")
    assert [json.loads(line) for line in path.read_text().splitlines()] == [{"k": 0}, {"k": 1}, {"k": 2}]
    assert cut_torn_tail(path) == 0  # a whole file is left alone
    path.write_text('{"k": 0')  # nothing whole survived
    assert cut_torn_tail(path) == len('{"k": 0') and path.read_text() == ""
    assert cut_torn_tail(tmp_path / "missing.jsonl") == 0
    with open_append(tmp_path / "new.jsonl") as fh:  # a new file is created
        fh.write("x\n")
    assert (tmp_path / "new.jsonl").read_text() == "x\n"
