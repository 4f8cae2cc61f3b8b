"""The inference watchdog: what sessions get when an inference round stalls.

A round running longer than `Settings.inference_stall_abort_s` (after `inference_stall_s`, `/health`
has already answered 503 `stalled`) is given up: `InferenceWorker.abandon_round` fails its requests
with `RoundAbandoned` and starts a new inference thread for the requests waiting behind it (a Python
thread cannot be stopped; the stuck one ends when its call returns, and whatever it then computes is
dropped). Each connection whose frame was in that round answers an error frame
`{"error": "stalled", "detail"}` and puts its session back at its last saved state
(`runtime.durable`: with write-behind saves, up to `durable_save_interval_s` before the last frame it
answered, or that frame itself with the interval 0; the stuck thread may still be
writing into the old streamer objects, which are dropped): `last_t_ns` says what was applied, the
client resends the samples after it and the connection carries on. With `state_backend=memory` the
session is restored from the in-memory store the same way.
"""

from __future__ import annotations

import asyncio
import logging

from service.api.runtime.context import AppContext
from service.api.runtime.worker import RoundAbandoned

log = logging.getLogger("orinet.worker")


def check_once(ctx: AppContext) -> int:
    """Abandon the running round when it is past the bound; how many requests were failed."""
    bound = ctx.settings.inference_stall_abort_s
    busy = ctx.worker.busy_s()
    if busy <= bound:
        return 0
    n = ctx.worker.abandon_round(RoundAbandoned(
        f"the inference round this frame was in ran over {bound:g} s (ORINET_INFERENCE_STALL_ABORT_S) and was given "
        "up; nothing of the frame was applied: the session is back at its last saved state (see last_t_ns in "
        "GET /sessions/ID or on reconnect); resend the samples after it"))
    if n:
        log.warning("inference round stalled for %.1f s: given up, %d request(s) failed, a new inference thread "
                    "started", busy, n)
    return n


async def stall_watchdog(ctx: AppContext) -> None:
    period = min(1.0, ctx.settings.inference_stall_abort_s / 4)
    while True:
        await asyncio.sleep(period)
        check_once(ctx)
