"""Garble every file of a run directory in turn (truncate, flip bytes, delete): `resume`, `eval`
and `plot` either work, exactly, or exit 2 with one line naming the file; never a traceback,
never a change to the files left intact."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from gpskit.cli import main
from gpskit.experiment.storage import read_csv

FILES = ["config.json", "task.json", "metrics.csv", "checkpoint.npz", "samples/iter_0000.npz",
         "samples/iter_0001.npz"]
TIMING = ("time_sampling", "time_update")


def _garble(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "delete":
        path.unlink()
    elif how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif how == "flip":  # flip bytes in the middle (a few, spread, so that zip CRCs and JSON notice)
        b = bytearray(data)
        for i in range(len(b) // 3, len(b) // 3 + 24, 3):
            b[i] ^= 0x5A
        path.write_bytes(bytes(b))
    elif how == "junk":  # not UTF-8 from the first byte
        path.write_bytes(b"\xff\xfe\x00" + data[3:])
    else:  # "value": the digits of the first line after the first that has any become letters
        lines = data.split(b"\n")
        n = next((i for i in range(1, len(lines)) if re.search(rb"\d", lines[i])), None)
        if n is not None:
            lines[n] = re.sub(rb"\d", b"x", lines[n])
        path.write_bytes(b"\n".join(lines))


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and p.name != ".lock" and "plots" not in p.parts}


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    d = tmp_path_factory.mktemp("pristine") / "run"
    assert main(["--quiet", "train", "pointmass", "--iterations", "2", "--samples", "3", "--out", str(d)]) == 0
    full = tmp_path_factory.mktemp("full") / "run"
    shutil.copytree(d, full)
    assert main(["--quiet", "resume", str(full), "--iterations", "3"]) == 0
    return d, _strip(read_csv(full / "metrics.csv"))


@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("how", ["truncate", "flip", "delete", "junk", "value"])
@pytest.mark.parametrize("command", ["resume", "eval", "plot"])
def test_a_garbled_file_is_refused_by_name_or_harmless(tmp_path, capsys, pristine, name, how, command):
    src, expected = pristine
    d = tmp_path / "run"
    shutil.copytree(src, d)
    _garble(d / name, how)
    before = _snapshot(d)
    args = {"resume": ["resume", str(d), "--iterations", "3"], "eval": ["eval", str(d), "--samples", "2"],
            "plot": ["plot", str(d)]}[command]
    capsys.readouterr()
    rc = main(["--quiet", *args])
    err = capsys.readouterr().err.strip()
    assert rc in (0, 2), err
    if rc == 2:
        assert len(err.splitlines()) == 1 and err.startswith("gpskit: error:"), err
        assert Path(name).name in err, f"the message does not name {name}: {err}"
        assert _snapshot(d) == before, "a refused command changed the run's files"
    elif command == "resume":
        # Working means working exactly: the metrics an uninterrupted run has.
        assert _strip(read_csv(d / "metrics.csv")) == expected
