"""A session table without a server, for the tests and benchmarks that drive sessions directly
(`tests/test_durable.py`, `benchmarks/durable_cost.py`).

- `session_table(store, settings)`: a `SessionStore` whose durability writes to `store`.
- `push_frame(session, samples)`: what the connection does with a batch frame, without the socket:
  the timeline admits the t_ns, the streamer pushes, the counters and `last_t_ns` move on, a started
  session is adopted; returns (the streamer's output, the op a save records).
- `Q0`, `BIAS`: a start near V1_01_easy's first pose (not quite unit, as a client may send it) and that
  flight's ground-truth gyro bias.
"""

from __future__ import annotations

import numpy as np

from service.api.runtime.durable import Durability
from service.api.runtime.methods import MethodRegistry
from service.api.runtime.metrics import Metrics
from service.api.runtime.sessions import SessionStore
from service.api.settings import Settings
from service.core.streaming import Emitted, Samples

Q0 = np.array([0.06, -0.83, -0.02, -0.55])
BIAS = np.array([-0.002229, 0.0207, 0.07635])


def session_table(store, settings: Settings | None = None) -> SessionStore:
    settings = settings or Settings(state_backend="memory")
    table = SessionStore(settings, MethodRegistry(settings.model), Metrics())
    table.durable = Durability(store, settings)
    return table


def push_frame(s, samples: Samples) -> tuple[Emitted, tuple[str, Samples]]:
    """What the connection does with a frame, without the socket: timeline, streamer, adoption."""
    admitted = s.timeline.admit(samples.t_ns, s.last_t_ns)
    internal = Samples(admitted.t_ns, samples.gyro_rad_s, samples.accel_m_s2 if s.needs_accel else None)
    out = s.streamer.push(internal)
    s.samples_in += len(samples)
    s.last_t_ns = int(samples.t_ns[-1])
    s.adopt_started(MethodRegistry.batch_key)
    return out, ("push", internal)
