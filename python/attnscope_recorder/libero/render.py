"""Cheaper offscreen rendering for LIBERO envs under Mesa's software EGL.

MuJoCo's reflections (LIBERO's table and floor materials are reflective) and shadows take about
two thirds of an env step's time at 64 x 64 here (366 ms -> 112 ms per step measured on this
machine with both cameras; the physics is a few ms). `fast_render(env)` turns both off in the
env's offscreen scene. The frames differ from LIBERO's defaults (no shadows, no reflections),
so a policy trained on frames rendered this way should be evaluated and recorded the same way:
`libero.demos`, `libero.evaluate` and the staged recordings all call it after every reset (a
hard reset builds a new render context). `ATTNSCOPE_FULL_RENDER=1` keeps LIBERO's defaults.
"""

from __future__ import annotations

import os


def fast_render(env) -> bool:
    """Turns shadows and reflections off in the env's offscreen render context; True when it
    did (False without a renderer or with ATTNSCOPE_FULL_RENDER=1)."""
    if os.environ.get("ATTNSCOPE_FULL_RENDER") == "1":
        return False
    sim = env.sim
    ctx = getattr(sim, "_render_context_offscreen", None)
    if ctx is None:
        return False
    import mujoco

    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return True


RENDER_NOTE = "MuJoCo offscreen, shadows and reflections off (attnscope_recorder.libero.render.fast_render)"
