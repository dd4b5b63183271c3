"""The Zenoh telemetry sink: the control loop hands over samples, a thread batches and publishes them.

WHY a thread behind a bounded queue: the loop must never wait for the network. `offer` is a
length check and a deque append (no lock, no allocation beyond the deque slot); when the queue is
full the sample is dropped and counted, and the count travels in every batch (`dropped_total`).
JSON encoding and `put` happen on the publisher thread with CongestionControl.DROP, so a stalled
subscriber (SIGSTOP) cannot stall the publisher either (a put waits at most WAIT_BEFORE_DROP_US
for room); subscribers see any loss as a seq gap.

Events (faults, state changes) go through a second bounded queue and are published with
CongestionControl.BLOCK (reliable) from the same thread: an event is never dropped by Zenoh, and
if the event queue itself overflows the thread publishes a warning saying how many were lost.

Wire format: see service/telemetry/schema.py and docs/telemetry.md.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import zenoh

from service.sample import CycleSample, TelemetrySink
from service.telemetry import schema
from service.telemetry.session import ZenohConfigSource, close_session, drop_query, open_session, undeclare

log = logging.getLogger(__name__)

StatusProvider = Callable[[], Mapping[str, Any]]

_EventItem = tuple[float, float, str, str, dict[str, object]]
_JOIN_TIMEOUT_S: Final = 5.0
# How long a batch may wait for room in Zenoh's transmission queue before Zenoh drops it [µs].
# WHY: Zenoh's default is 1 ms, and its data queue holds two batches: a dashboard that read
# nothing for a few ms on this VM lost a batch (a 3-sample gap in one of ten pinned 60 s runs,
# bench_realtime.py). 50 ms rides out such hold-ups; the wait is on the publisher thread (in the
# daemon, a process of its own: `service/telemetry/worker.py`), whose queue holds 20 s of samples,
# and a subscriber stopped for longer still costs a gap, counted, never a stalled publisher. A
# config that names the setting keeps its own value. Behind a router, the router's own setting
# decides for its link to the subscriber (config/zenoh/router-tls.json5 sets the same 50 ms).
WAIT_BEFORE_DROP_KEY: Final = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
WAIT_BEFORE_DROP_US: Final = 50_000


@dataclass(slots=True)
class TelemetryStats:
    """Counters of one ZenohTelemetry; offered == published + dropped + publish_errors_samples + queued."""

    offered: int = 0
    published: int = 0  # samples handed to zenoh put
    dropped: int = 0  # samples refused because the queue was full (or offered after close)
    batches: int = 0
    max_queue_depth: int = 0
    events_published: int = 0
    events_dropped: int = 0
    publish_errors: int = 0
    publish_errors_samples: int = 0  # samples in batches that failed to encode/put


def _default_status() -> Mapping[str, Any]:
    return {"state": "disabled", "controller": "unknown", "cycles": 0, "stats": {}}


def publisher_overrides(source: ZenohConfigSource, overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """The publisher's own session settings, unless the user's config or `overrides` set them."""
    mine = dict(overrides or {})
    if WAIT_BEFORE_DROP_KEY not in mine and not _sets_wait_before_drop(source):
        mine[WAIT_BEFORE_DROP_KEY] = WAIT_BEFORE_DROP_US
    return mine


def _sets_wait_before_drop(source: ZenohConfigSource) -> bool:
    """Whether a config file or dict names the setting (a zenoh.Config cannot say: it has a value
    for every key, so it is taken as the user's whole choice)."""
    if isinstance(source, zenoh.Config):
        return True
    if isinstance(source, Mapping):
        node: Any = source
        for part in WAIT_BEFORE_DROP_KEY.split("/"):
            if not isinstance(node, Mapping) or part not in node:
                return False
            node = node[part]
        return True
    path = Path(source)
    return path.is_file() and WAIT_BEFORE_DROP_KEY.rsplit("/", 1)[1] in path.read_text()


class ZenohTelemetry(TelemetrySink):
    """A `TelemetrySink` (offer/event/close) publishing schema-v2 telemetry on Zenoh.

    Also serves `mrm/<robot>/status` (from `status_provider`, called on a Zenoh thread: it must be
    cheap and thread-safe, e.g. return a snapshot) and holds the `mrm/<robot>/alive` token.
    Samples are referenced, not copied: the loop must not mutate a sample's arrays after offering.
    """

    def __init__(
        self,
        zenoh_config: ZenohConfigSource,
        *,
        robot: str,
        joint_names: Sequence[str],
        signal_labels: Mapping[str, str] | None = None,
        status_provider: StatusProvider | None = None,
        batch_samples: int = 50,
        batch_period_s: float = 0.05,
        queue_samples: int = 20_000,
        queue_events: int = 1_024,
        overrides: Mapping[str, Any] | None = None,
        session: zenoh.Session | None = None,
    ) -> None:
        if batch_samples < 1 or batch_period_s <= 0 or queue_samples < 1 or queue_events < 1:
            raise ValueError("batch_samples, batch_period_s, queue_samples and queue_events must be positive")
        schema.telemetry_key(robot)  # validates the robot name before anything is opened
        if robot == "*":
            raise ValueError("robot must be a concrete name")
        self.robot = robot
        self.joint_names = tuple(joint_names)
        self.signal_labels = dict(signal_labels or {})  # legend text per law signal, sent with each batch
        self._status_provider = status_provider or _default_status
        self._batch = batch_samples
        self._period_s = batch_period_s
        self._capacity = queue_samples
        self._event_capacity = queue_events
        self._samples: collections.deque[CycleSample] = collections.deque()
        self._events: collections.deque[_EventItem] = collections.deque()
        self._wake = threading.Event()
        self._stopping = False
        self._flush_requested = False
        self._closed = False
        self._close_lock = threading.Lock()
        self._last_t_s = 0.0
        self._events_dropped_reported = 0
        self.stats_counters = TelemetryStats()

        self._owns_session = session is None
        if session is None:
            session = open_session(zenoh_config, overrides=publisher_overrides(zenoh_config, overrides))
        self.session = session
        try:
            self._pub = self.session.declare_publisher(
                schema.telemetry_key(robot),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA,
            )
            self._event_pub = self.session.declare_publisher(
                schema.events_key(robot),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.DATA_HIGH,
            )
            self._status_queryable = self.session.declare_queryable(schema.status_key(robot), self._on_status)
            self._token = self.session.liveliness().declare_token(schema.alive_key(robot))
        except BaseException:
            if self._owns_session:
                close_session(self.session)
            raise
        self._thread = threading.Thread(target=self._run, name=f"zenoh-telemetry-{robot}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ loop side (never blocks)

    def offer(self, sample: CycleSample) -> None:
        """Queue one sample for publication; drops and counts it if the queue is full."""
        st = self.stats_counters
        st.offered += 1
        q = self._samples
        depth = len(q)
        if depth >= self._capacity or self._stopping:
            st.dropped += 1
            return
        q.append(sample)
        self._last_t_s = sample.t_s
        if depth >= st.max_queue_depth:
            st.max_queue_depth = depth + 1
        if depth + 1 >= self._batch and not self._wake.is_set():
            self._wake.set()

    def event(self, kind: str, message: str, **fields: object) -> None:
        """Queue an event; `t_s=` in fields sets its controller time (default: the last sample's t_s)."""
        t_s = fields.pop("t_s", self._last_t_s)
        if kind not in schema.EVENT_KINDS:
            fields["given_kind"] = kind
            kind = "warning"
        if len(self._events) >= self._event_capacity or self._stopping:
            self.stats_counters.events_dropped += 1
            return
        t = float(t_s) if isinstance(t_s, (int, float)) else self._last_t_s
        self._events.append((time.time(), t, kind, str(message), fields))
        self._wake.set()

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Publish what is queued now (partial batch included); True once every offered sample is
        accounted for (published, dropped or failed). Not for the control loop: it waits."""
        deadline = time.monotonic() + timeout_s
        st = self.stats_counters
        while True:
            if st.published + st.dropped + st.publish_errors_samples >= st.offered and not self._events:
                return True
            if time.monotonic() >= deadline:
                return False
            self._flush_requested = True
            self._wake.set()
            time.sleep(0.002)

    def close(self) -> None:
        """Publish everything queued, then undeclare and close the session (idempotent)."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._stopping = True
        self._wake.set()
        self._thread.join(_JOIN_TIMEOUT_S)
        if self._thread.is_alive():
            log.warning("telemetry thread did not finish within %.1f s; closing anyway", _JOIN_TIMEOUT_S)
        for entity in (self._token, self._status_queryable, self._pub, self._event_pub):
            undeclare(entity)
        if self._owns_session:
            close_session(self.session)

    # ------------------------------------------------------------------ introspection

    def stats(self) -> dict[str, int]:
        """A snapshot of the counters (safe to call from any thread; values are plain ints)."""
        return asdict(self.stats_counters)

    @property
    def queue_depth(self) -> int:
        return len(self._samples)

    @property
    def free_slots(self) -> int:
        """How many samples `offer` takes now without dropping."""
        return self._capacity - len(self._samples)

    def count_dropped(self, n: int) -> None:
        """Samples lost before they reached this publisher (the loop's ring overran): counted, so
        `dropped_total` in every batch stays the whole story."""
        self.stats_counters.dropped += n
        self.stats_counters.offered += n

    @property
    def has_subscribers(self) -> bool:
        """Whether a telemetry subscriber is currently matched (tools wait on this before starting)."""
        status: Any = self._pub.matching_status  # a MatchingStatus at runtime, `bool` in the stubs
        return bool(getattr(status, "matching", status))

    # ------------------------------------------------------------------ publisher thread

    def _run(self) -> None:
        pending_since: float | None = None
        timeout = self._period_s
        while True:
            self._wake.wait(timeout)
            self._wake.clear()
            stopping = self._stopping
            flush, self._flush_requested = self._flush_requested, False
            self._publish_events()
            while len(self._samples) >= self._batch:
                self._publish_samples(self._batch)
                self._publish_events()  # an event never waits behind a backlog of batches
            now = time.monotonic()
            if self._samples:
                pending_since = now if pending_since is None else pending_since
                if stopping or flush or now - pending_since >= self._period_s:
                    self._publish_samples(len(self._samples))
                    pending_since = None
            else:
                pending_since = None
            timeout = (
                self._period_s if pending_since is None else max(0.0, self._period_s - (now - pending_since))
            )
            if stopping and not self._samples and not self._events:
                self._publish_events()  # a final "events dropped" warning, if any
                self._linger()
                return

    def _publish_samples(self, n: int) -> None:
        q = self._samples
        chunk: list[CycleSample] = []
        for _ in range(min(n, len(q))):
            sample = q.popleft()
            # A queue overflow leaves a seq gap: the wire format requires contiguous batches.
            if chunk and sample.seq != chunk[-1].seq + 1:
                self._put_batch(chunk)
                chunk = []
            chunk.append(sample)
        if chunk:
            self._put_batch(chunk)

    def _put_batch(self, chunk: list[CycleSample]) -> None:
        st = self.stats_counters
        try:
            payload = schema.encode_batch(
                chunk,
                robot=self.robot,
                joint_names=self.joint_names,
                dropped_total=st.dropped,
                labels=self.signal_labels,
            )
            self._pub.put(payload)
        except (ValueError, zenoh.ZError) as exc:
            st.publish_errors += 1
            st.publish_errors_samples += len(chunk)
            log.warning("telemetry batch seq %d..%d not published: %s", chunk[0].seq, chunk[-1].seq, exc)
            return
        st.published += len(chunk)
        st.batches += 1

    def _publish_events(self) -> None:
        st = self.stats_counters
        while self._events:
            t_wall, t_s, kind, message, fields = self._events.popleft()
            self._put_event(t_wall, t_s, kind, message, fields)
        lost = st.events_dropped - self._events_dropped_reported
        if lost > 0:
            self._events_dropped_reported = st.events_dropped
            self._put_event(
                time.time(),
                self._last_t_s,
                "warning",
                f"{lost} events dropped (event queue full)",
                {"lost": lost},
            )

    def _put_event(
        self, t_wall: float, t_s: float, kind: str, message: str, fields: dict[str, object]
    ) -> None:
        st = self.stats_counters
        try:
            payload = schema.encode_event(
                robot=self.robot, kind=kind, message=message, t_s=t_s, t_wall_unix_s=t_wall, fields=fields
            )
            self._event_pub.put(payload)
        except (ValueError, TypeError, zenoh.ZError) as exc:
            st.publish_errors += 1
            log.warning("event %r not published: %s", message, exc)
            return
        st.events_published += 1

    def _linger(self) -> None:
        # Closing a session discards data still in Zenoh's tx queue; give a connected subscriber a
        # moment to receive the tail. Bounded and only at shutdown.
        if self.stats_counters.batches or self.stats_counters.events_published:
            time.sleep(0.1)

    # ------------------------------------------------------------------ zenoh callbacks

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            status = dict(self._status_provider())
            stats = dict(status.get("stats") or {})
            stats["telemetry"] = self.stats()
            payload = schema.encode_status(
                robot=self.robot,
                state=str(status.get("state", "disabled")),
                controller=str(status.get("controller", "unknown")),
                cycles=int(status.get("cycles", 0)),
                stats=stats,
            )
        except Exception as exc:  # a broken provider must not kill the zenoh callback thread
            log.warning("status provider failed: %s", exc)
            query.reply_err(schema.encode_reply(False, f"status unavailable: {exc}"))
        else:
            query.reply(schema.status_key(self.robot), payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        finally:
            drop_query(query)
