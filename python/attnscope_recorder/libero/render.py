"""Cheaper offscreen rendering for LIBERO envs under Mesa's software EGL.

MuJoCo's reflections (LIBERO's table and floor materials are reflective) and shadows take about
two thirds of an env step's time at 64 x 64 here (366 ms -> 112 ms per step measured on this
machine with both cameras; the physics is a few ms). `fast_render(env)` turns both off in the
env's offscreen scene. It also renders without multisampling (robosuite's model asks for 4x
MSAA, `vis.quality.offsamples`) into an offscreen buffer of the cameras' size (LIBERO's is
640 x 480): 553 -> 320-407 ms per step at 64 x 64 with both cameras on this machine at a load
average of 20 (`mjr_readPixels`, which resolves the multisampled buffer, went from 132 to 19-27
ms a camera; `mjr_render` from 184 to 115-128 ms); the frames' edges are aliased (mean absolute
difference 5.3 of 255 on an agentview frame, 14% of the pixels by more than 10). The frames differ from LIBERO's defaults (no shadows, no reflections),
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
    # No multisampling, and a buffer as large as the largest camera (the buffers are made again
    # with the context's sample count; a hard reset makes a new context, hence after each reset).
    inner = getattr(env, "env", env)
    hs, ws = getattr(inner, "camera_heights", None), getattr(inner, "camera_widths", None)
    hs = [hs] if isinstance(hs, int) else list(hs or [])
    ws = [ws] if isinstance(ws, int) else list(ws or [])
    if hs and ws:
        ctx.con.offSamples = 0
        mujoco.mjr_resizeOffscreen(int(max(ws)), int(max(hs)), ctx.con)
    return True


RENDER_NOTE = ("MuJoCo offscreen, shadows, reflections and multisampling off, a buffer of the cameras' size "
               "(attnscope_recorder.libero.render.fast_render)")
