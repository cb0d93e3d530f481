"""The command lines over the library (attnscope_recorder.errors): a bad request is one line on
stderr and an exit code (2: the request; 1: what it needs is missing), never a traceback and
never SystemExit from the library; the faithfulness command's `--policy` names an adapter
(`MODULE:FUNCTION`, or an alias), so faithfulness itself knows no policy family."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import h5py
import pytest
import torch

from attnscope_recorder import RecorderError, SetupError, UsageError
from attnscope_recorder.errors import command, exit_code
from attnscope_recorder.faithfulness import POLICIES, adapter, main as faith_main

from models import TARGETS, NanoPolicy

PY = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HAS_LIBERO = importlib.util.find_spec("libero") is not None


def _run(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=PY + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=PY, env=env,
                          timeout=timeout)


def test_command_turns_library_errors_into_exit_codes(capsys):
    @command("prog")
    def main(argv=None):
        kind = argv[0]
        if kind == "usage":
            raise UsageError("no task 'x'")
        if kind == "setup":
            raise SetupError("libero is not installed")
        if kind == "bug":
            raise KeyError("a bug")
        return 0

    assert main(["ok"]) == 0
    assert main(["usage"]) == 2 and capsys.readouterr().err == "prog: no task 'x'\n"
    assert main(["setup"]) == 1 and capsys.readouterr().err == "prog: libero is not installed\n"
    with pytest.raises(KeyError):        # not a bad request: a bug keeps its traceback
        main(["bug"])
    assert exit_code(RecorderError("x")) == 1 and exit_code(UsageError("x")) == 2
    assert issubclass(UsageError, RecorderError) and issubclass(SetupError, RecorderError)


def test_no_library_module_raises_system_exit():
    """SystemExit belongs to the command lines' `main`s only (errors.command returns codes): no
    module of the package raises it."""
    pkg = os.path.join(PY, "attnscope_recorder")
    hits = []
    for d, _, files in os.walk(pkg):
        for f in files:
            if f.endswith(".py"):
                p = os.path.join(d, f)
                for i, line in enumerate(open(p, encoding="utf-8"), 1):
                    if "raise SystemExit" in line:
                        hits.append(f"{os.path.relpath(p, PY)}:{i}")
    assert not hits, hits


# A `--policy MODULE:FUNCTION` adapter outside the package: the tests' NanoPolicy, seed 0.
def nano_adapter(f, options):
    from attnscope_recorder import Recorder

    torch.manual_seed(options.seed)
    policy = NanoPolicy().eval()
    return (Recorder(policy, "blocks.*.attn", TARGETS, replay=True, action=lambda out: out["action"][0]),
            f"NanoPolicy, seed {options.seed}")


def test_faithfulness_policy_names_an_adapter(tmp_path, capsys):
    from test_faithfulness import record_nano

    p = tmp_path / "ep.h5"
    record_nano(p, steps=2, seed=0)
    assert faith_main([str(p), "--policy", "test_commands:nano_adapter", "--seed", "0"]) == 0
    with h5py.File(p, "r") as f:
        g = f["faithfulness"]
        assert g.attrs["replay"] == "passed" and g.attrs["policy"] == "NanoPolicy, seed 0"
        assert g["knockout/action/curves_action"].shape[:2] == (2, len(g.attrs["methods"]))
    capsys.readouterr()
    # Another seed is another policy: the replay refuses it, per file, exit code 1.
    assert faith_main([str(p), "--policy", "test_commands:nano_adapter", "--seed", "3"]) == 1
    assert "differs from the recording" in capsys.readouterr().err
    # An adapter that is not there: a usage error naming it, before any file is opened.
    assert faith_main([str(p), "--policy", "test_commands:no_such"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("faithfulness: --policy test_commands:no_such: cannot import") and "no_such" in err
    assert faith_main([str(p), "--policy", "nonsense"]) == 2
    assert "expected one of baku-arch, baku or MODULE:FUNCTION" in capsys.readouterr().err


def test_policy_aliases_are_the_adapters_functions():
    from attnscope_recorder import baku_repo
    from attnscope_recorder.policies import baku_arch

    assert adapter("baku-arch") is baku_arch.faithfulness_recorder
    assert adapter("baku") is baku_repo.faithfulness_recorder
    assert set(POLICIES) == {"baku-arch", "baku"}


@pytest.mark.skipif(HAS_LIBERO, reason="LIBERO is installed here: the set-up error cannot show")
def test_libero_commands_without_libero_say_what_to_install():
    """Without LIBERO, each LIBERO command line says what is missing, in one line, exit 1."""
    for mod, args in (("attnscope_recorder.libero.rollout", ["--tasks", "7", "--out", "x"]),
                      ("attnscope_recorder.libero.expert", ["--tasks", "7"])):
        p = _run(mod, *args)
        assert p.returncode == 1, (mod, p.stderr)
        assert "libero is not installed: see docs/LIBERO.md" in p.stderr, (mod, p.stderr)
        assert "Traceback" not in p.stderr, (mod, p.stderr)


def test_a_bad_request_is_one_line_and_exit_2(tmp_path):
    p = _run("attnscope_recorder.libero.evaluate", "--checkpoint", str(tmp_path / "none.pt"))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip() == f"python -m attnscope_recorder.libero.evaluate: {tmp_path / 'none.pt'}: no such checkpoint"
    p = _run("attnscope_recorder.libero.rollout", "--faithfulness", "--format", "pickle")
    assert p.returncode == 2 and "--faithfulness reads HDF5 episodes" in p.stderr and "Traceback" not in p.stderr
