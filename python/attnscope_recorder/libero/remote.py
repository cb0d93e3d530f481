"""A LIBERO env in another Python interpreter: for a policy whose venv is not LIBERO's.

LIBERO's stack pins NumPy 1 and runs on Debian's torch 1.13 (docs/LIBERO.md); a policy that
needs torch 2 (its MKL matrix products are about ten times faster than netlib's reference BLAS,
which Debian's torch uses where no optimised BLAS is installed), or LeRobot's, runs in another
venv. `remote_factory(python)` is an `env.EnvFactory` whose envs live in a child process of that
interpreter (`python -m attnscope_recorder.libero.remote`,
this package taken from the same checkout): the rollout calls `reset`, `seed`,
`set_init_state`, `step`, `check_success` and `close` as on LIBERO's env, and the observations
come back as NumPy arrays.

The wire: one request or reply per message, a 4-byte length and a pickle of plain Python values
(dicts, lists, tuples, str, numbers, None, bytes), NumPy arrays sent as (dtype, shape, bytes):
the two sides' NumPy versions need not agree. A child that dies, or an error in it, is a
`SetupError` naming what it was asked and what it said.
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
from types import SimpleNamespace
from typing import Any, BinaryIO, List, Optional

import numpy as np

from ..errors import SetupError
from .env import TaskEnv

_ND = "__ndarray__"


def encode(x: Any) -> Any:
    """`x` with every NumPy array (and NumPy scalar) as plain values."""
    if isinstance(x, np.ndarray):
        a = np.ascontiguousarray(x)
        return (_ND, a.dtype.str, list(a.shape), a.tobytes())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: encode(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(encode(v) for v in x)
    return x


def decode(x: Any) -> Any:
    if isinstance(x, tuple) and len(x) == 4 and x[0] == _ND:
        return np.frombuffer(x[3], dtype=np.dtype(x[1])).reshape(x[2]).copy()
    if isinstance(x, dict):
        return {k: decode(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(decode(v) for v in x)
    return x


def send(fh: BinaryIO, obj: Any) -> None:
    data = pickle.dumps(encode(obj), protocol=4)
    fh.write(struct.pack("<I", len(data)) + data)
    fh.flush()


def recv(fh: BinaryIO) -> Any:
    head = fh.read(4)
    if len(head) < 4:
        raise EOFError("the other side closed the pipe")
    (n,) = struct.unpack("<I", head)
    data = fh.read(n)
    if len(data) < n:
        raise EOFError("the other side closed the pipe inside a message")
    return decode(pickle.loads(data))


class RemoteEnv:
    """LIBERO's env of one task, in a child process (see the module docstring)."""

    def __init__(self, python: str, task_id: int, suite: str, size: int, fast_render: bool):
        pkg_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = dict(os.environ)
        env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            self._p = subprocess.Popen([python, "-m", "attnscope_recorder.libero.remote"], stdin=subprocess.PIPE,
                                       stdout=subprocess.PIPE, env=env)
        except OSError as e:
            raise SetupError(f"cannot start the LIBERO interpreter {python}: {e}") from e
        self.python = python
        info = self._call("make", task_id=task_id, suite=suite, size=size, fast_render=fast_render)
        self.task = SimpleNamespace(**info["task"])
        self.init_states: List[np.ndarray] = info["init_states"]
        self.bddl: str = info["bddl"]
        self.name: str = info["env_name"]

    def _call(self, op: str, **kw: Any) -> Any:
        try:
            send(self._p.stdin, {"op": op, **kw})
            reply = recv(self._p.stdout)
        except (OSError, EOFError) as e:
            code = self._p.poll()
            raise SetupError(f"the LIBERO interpreter {self.python} stopped while asked to {op}"
                             f"{'' if code is None else f' (exit status {code})'}: {e}; its stderr says why") from e
        if "error" in reply:
            raise SetupError(f"the LIBERO env (in {self.python}) failed to {op}: {reply['error']}")
        return reply.get("value")

    def seed(self, s: int) -> None:
        self._call("seed", seed=int(s))

    def reset(self):
        return self._call("reset")

    def set_init_state(self, state):
        return self._call("set_init_state", state=np.asarray(state))

    def step(self, action):
        obs, reward, done, info = self._call("step", action=np.asarray(action, dtype=np.float64))
        return obs, reward, done, info

    def check_success(self) -> bool:
        return bool(self._call("check_success"))

    def close(self) -> None:
        if self._p.poll() is None:
            try:
                self._call("close")
            except SetupError:
                pass
            try:
                self._p.stdin.close()
            except OSError:
                pass
            try:
                self._p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self._p.kill()
                self._p.wait()


def remote_factory(python: str, suite_name: str = "libero_90", size: int = 128, fast_render: bool = False):
    """An `env.EnvFactory` whose envs run in `python` (a LIBERO venv's interpreter). The
    `TaskEnv.env` is a `RemoteEnv`; its `task` has LIBERO's task fields (name, language,
    problem_folder, bddl_file)."""

    def make(task_id: int) -> TaskEnv:
        r = RemoteEnv(python, int(task_id), suite_name, size, fast_render)
        return TaskEnv(r, r.task, r.init_states, r.bddl)

    return make


def _serve(inp: BinaryIO, out: BinaryIO) -> None:
    """The child's loop: LIBERO's env of one task, driven by the parent's requests."""
    from . import env as libero_env

    env = None
    while True:
        try:
            req = recv(inp)
        except EOFError:
            break
        op = req.get("op")
        try:
            if op == "make":
                libero_env.prepare_libero()
                e, task, init_states, bddl = libero_env.make_env(req["task_id"], req["suite"], render=True,
                                                                 size=req["size"], fast_render=req["fast_render"])
                env = e
                value = {"task": {"name": task.name, "language": task.language,
                                  "problem_folder": task.problem_folder, "bddl_file": task.bddl_file},
                         "init_states": [np.asarray(s) for s in init_states], "bddl": bddl,
                         "env_name": type(getattr(e, "env", e)).__name__}
            elif env is None:
                raise RuntimeError(f"{op!r} before the env was made")
            elif op == "seed":
                value = env.seed(req["seed"])
            elif op == "reset":
                value = env.reset()
            elif op == "set_init_state":
                value = env.set_init_state(req["state"])
            elif op == "step":
                obs, reward, done, info = env.step(req["action"])
                value = (obs, float(reward), bool(done), {k: v for k, v in dict(info).items()
                                                          if isinstance(v, (bool, int, float, str, np.ndarray))})
            elif op == "check_success":
                value = bool(env.check_success())
            elif op == "close":
                env.close()
                env = None
                send(out, {"value": None})
                break
            else:
                raise RuntimeError(f"unknown request {op!r}")
            send(out, {"value": value})
        except Exception as e:  # noqa: BLE001 - sent to the parent, which raises it
            send(out, {"error": f"{type(e).__name__}: {e}"})


if __name__ == "__main__":
    # stdout carries the replies: anything LIBERO prints goes to stderr instead.
    _out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    _serve(sys.stdin.buffer, _out)
