"""One service's presence on Zenoh: liveliness, typed publish/subscribe/request, rejections.

Every farside service builds one ``Node`` in its ``main`` and declares through it, so
every receiver handles bad input the same way: the message is dropped, counted under
"<key>: <cause>", logged once per cause, and a request is answered with the reason.
Before anything is copied or decoded, a payload over its type's ``MAX_BYTES`` and a
message beyond its key's rate limit (``common.limits``) are refused the same way.

One subscription per key per process: ``subscribe``, ``subscribe_raw`` and ``latest`` on a
key this Node already subscribes add a handler to that key's fan-out instead of a second
Zenoh subscriber. A sample is then copied once, decoded once per message type, and checked
(size, rate, schema, expiry) once: two handlers of a frame key cost one decode, and a bad
sample is counted once, not once per handler.

Each Node's health carries ``cpu_percent``: the process's CPU time (user + system, as in
/proc/self/stat) over the last health period, in % of one core. A service is one process.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import Executor
from typing import Generic, TypeVar

import zenoh

from common import wiring
from common.codec import DEFAULT_MAX_BYTES
from common.errors import WireError
from common.keys import Keys
from common.limits import TokenBucket, limit_for, rate_limits
from common.messages import Message, Reply, ServiceHealth, decode, encode, expired_reason
from common.rerun.stream import RerunLog

M = TypeVar("M", bound=Message)

log = logging.getLogger(__name__)

REASON_MAX_CHARS = 1024  # Reply.reason's wire limit
NO_ANSWER = "no answer"  # how a Reply that no service sent begins (timeouts, transport errors)


class Rejections:
    """Counts rejected inputs by key and cause; logs the first of each cause."""

    def __init__(self, logger: logging.Logger) -> None:
        self._log = logger
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def add(self, key: str, error: WireError | str, cause: str | None = None) -> None:
        tag = f"{key}: {cause or getattr(error, 'cause', 'invalid')}"
        with self._lock:
            first = tag not in self.counts
            self.counts[tag] = self.counts.get(tag, 0) + 1
        if first:
            self._log.warning("rejected on %s: %s (further ones counted, not logged)", key, error)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())


class WiringError(RuntimeError):
    """A service declared what common/wiring.py does not say it does: a programming error,
    raised at once so the first test that starts the service names it."""


class Outlet(Generic[M]):
    """A typed publisher that numbers what it sends."""

    def __init__(self, publisher: zenoh.Publisher, key: str = "", message: str | None = None) -> None:
        self._publisher = publisher
        self._seq = 0
        self._lock = threading.Lock()
        self._unchecked = (key, message) if message else None  # the first message's type, once

    def put(self, msg: M) -> None:
        if self._unchecked is not None:
            key, message = self._unchecked
            if type(msg).__name__ != message:
                raise WiringError(f"{key} carries {message}, not {type(msg).__name__} (common/wiring.py)")
            self._unchecked = None
        with self._lock:
            self._seq += 1
            msg.seq = self._seq
        self._publisher.put(encode(msg))


def oversize_reason(key: str, payload: zenoh.ZBytes | None, max_bytes: int) -> str | None:
    """Why a payload is too large to even copy out of Zenoh, or None (checked before decoding)."""
    size = 0 if payload is None else len(payload)
    return f"payload of {size} bytes exceeds the limit of {max_bytes} on {key}" if size > max_bytes else None


class Latest(Generic[M]):
    """Newest-only delivery: keeps only the last sample, decoded when it is taken."""

    def __init__(self, key: str, msg_type: type[M], rejections: Rejections) -> None:
        self._key, self._type, self._rejections = key, msg_type, rejections
        self._cond = threading.Condition()
        self._payload: bytes | None = None
        self.received = 0
        self.overwritten = 0  # samples replaced before anyone took them

    def _put(self, payload: bytes) -> None:  # from the key's fan-out, size already checked
        with self._cond:
            if self._payload is not None:
                self.overwritten += 1
            self._payload = payload
            self.received += 1
            self._cond.notify_all()

    def take(self, timeout_s: float = 0.0) -> M | None:
        """The newest message not yet taken, waiting up to ``timeout_s``; None if none or bad."""
        with self._cond:
            if self._payload is None and timeout_s > 0:
                self._cond.wait(timeout_s)
            payload, self._payload = self._payload, None
        if payload is None:
            return None
        try:
            return decode(payload, self._type)
        except WireError as exc:
            self._rejections.add(self._key, exc)
            return None


class Subscription:
    """One handler registered on a key; ``undeclare`` removes it (the last one removes the
    Zenoh subscriber)."""

    def __init__(self, fanout: _Fanout, handler: object) -> None:
        self._fanout, self._handler = fanout, handler

    def undeclare(self) -> None:
        self._fanout.remove(self._handler)


class _Fanout:
    """The one Zenoh subscriber of a key in this process, and every handler registered on it.

    Per sample: the Latest slots get the bytes (each checks its own size limit); then one
    rate-limit token is taken for all the other handlers; raw handlers get the bytes; and
    the sample is decoded once per message type, every typed handler of that type getting
    the same message. A rejection is counted once per sample and cause, however many
    handlers would have seen it.
    """

    def __init__(self, node: Node, key: str) -> None:
        self.node, self.key = node, key
        self.bucket = node._bucket(key)
        self._lock = threading.Lock()
        self.slots: list[Latest] = []
        self.raw: list[tuple[Callable[[bytes], None], int]] = []  # (callback, max_bytes)
        self.typed: dict[type[Message], list[Callable[[Message], None]]] = {}
        self.subscriber: zenoh.Subscriber | None = node.session.declare_subscriber(key, self.on_sample)

    def add(self, handler: object, kind: str, extra: object = None) -> Subscription:
        with self._lock:
            if kind == "slot":
                self.slots = [*self.slots, handler]
            elif kind == "raw":
                self.raw = [*self.raw, (handler, extra)]
            else:
                self.typed = {**self.typed, extra: [*self.typed.get(extra, []), handler]}
        return Subscription(self, handler)

    def remove(self, handler: object) -> None:
        with self.node._fanout_lock, self._lock:  # copy-on-write: on_sample iterates without the lock
            self.slots = [s for s in self.slots if s is not handler]
            self.raw = [r for r in self.raw if r[0] is not handler]
            self.typed = {
                t: hs for t, hs in ((t, [h for h in hs if h is not handler]) for t, hs in self.typed.items()) if hs
            }
            empty = not (self.slots or self.raw or self.typed)
            subscriber, self.subscriber = (self.subscriber, None) if empty else (None, self.subscriber)
            if subscriber is not None:
                self.node._fanouts.pop(self.key, None)
        if subscriber is not None:
            try:
                subscriber.undeclare()
            except zenoh.ZError:
                pass  # already gone with the session

    def on_sample(self, sample: zenoh.Sample) -> None:
        key, payload, rejections = self.key, sample.payload, self.node.rejections
        slots, raw, typed = self.slots, self.raw, self.typed
        size = len(payload)
        data: bytes | None = None
        oversize_counted = False

        def fits(max_bytes: int) -> bool:
            nonlocal oversize_counted
            if size <= max_bytes:
                return True
            if not oversize_counted:
                rejections.add(key, oversize_reason(key, payload, max_bytes), cause="size")
                oversize_counted = True
            return False

        for slot in slots:
            if fits(slot._type.MAX_BYTES):
                data = payload.to_bytes() if data is None else data
                slot._put(data)
        if not (raw or typed):
            return
        if self.bucket is not None and not self.bucket.take():
            rejections.add(key, self.bucket.reason(key), cause="rate")
            return
        for callback, max_bytes in raw:
            if fits(max_bytes):
                data = payload.to_bytes() if data is None else data
                self.node._guarded(key, callback, data)
        for msg_type, handlers in typed.items():
            if not fits(msg_type.MAX_BYTES):
                continue
            data = payload.to_bytes() if data is None else data
            try:
                msg = decode(data, msg_type)
            except WireError as exc:
                rejections.add(key, exc)
                continue
            late = expired_reason(msg)
            if late:  # never act on a command late (e.g. queued behind a dead link)
                rejections.add(key, late, cause="expired")
                continue
            for handler in handlers:
                self.node._guarded(key, handler, msg)


class Node:
    """A service's Zenoh declarations. Close it (or use ``with``) to undeclare everything."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        keys: Keys,
        site: str,
        name: str,
        rerun: RerunLog | None = None,
        announce: bool = True,
    ) -> None:
        """``announce=False``: no liveliness token until ``announce()``, so a service is seen
        alive only once it has declared what it serves (``run_service`` does that)."""
        self.session, self.keys, self.site, self.name = session, keys, site, name
        self.log = logging.getLogger(f"farside.{site}.{name}")
        self.rejections = Rejections(self.log)
        self.stats: dict[str, float] = {}
        self.notes: dict[str, str] = {}  # reasons in words beside the stats (e.g. the journal's state)
        self.rerun = rerun if rerun is not None else RerunLog.off()  # this process's Rerun logging
        self._rate_limits = rate_limits(keys)
        self._wiring = wiring.service(site, name)  # None: a tool or a test, not checked
        self._wiring_checked: dict[tuple[str, str, str | None], wiring.Key | None] = {}
        self._declared: list[object] = []
        self._fanouts: dict[str, _Fanout] = {}  # key -> its one Zenoh subscriber in this process
        self._fanout_lock = threading.Lock()
        self._token: zenoh.LivelinessToken | None = None
        if announce:
            self.announce()
        self._health = self.publisher(keys.health(site, name))
        self._stop = threading.Event()
        self._health_thread = threading.Thread(target=self._publish_health, name=f"{name}-health", daemon=True)
        self._health_thread.start()

    def announce(self) -> None:
        """Declare this service's liveliness token (once): others see it alive from now on."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.keys.alive(self.site, self.name))

    # --- declarations ----------------------------------------------------------------

    def publisher(
        self,
        key: str,
        *,
        priority: zenoh.Priority | None = None,
        express: bool | None = None,
        drop: bool | None = None,
    ) -> Outlet:
        """A publisher with its key's QoS from common/wiring.py (``drop``: DROP congestion
        control, newest wins, over BLOCK, must arrive). A tool may set what its key lacks;
        a service may not differ from the wiring."""
        entry = self._checked("publishes", key, None)
        qos = entry.qos if entry is not None else wiring.Qos()
        chosen = (
            qos.zenoh_priority if priority is None else priority,
            qos.express if express is None else express,
            qos.drop if drop is None else drop,
        )
        if self._wiring is not None and entry is not None and chosen != (qos.zenoh_priority, qos.express, qos.drop):
            raise WiringError(f"{key}: QoS {chosen} differs from common/wiring.py's {qos}")
        pub = self.session.declare_publisher(
            key,
            priority=chosen[0],
            express=chosen[1],
            congestion_control=zenoh.CongestionControl.DROP if chosen[2] else zenoh.CongestionControl.BLOCK,
        )
        self._declared.append(pub)
        return Outlet(pub, key, None if entry is None else entry.message)

    def subscribe(self, key: str, msg_type: type[M], callback: Callable[[M], None]) -> Subscription:
        """Decode each sample and hand it to ``callback`` on Zenoh's thread (decoded once per
        sample for every callback of this type on ``key`` in this process)."""
        self._checked("subscribes", key, msg_type.__name__)
        return self._register(key, callback, "typed", msg_type)

    def subscribe_raw(
        self, key: str, callback: Callable[[bytes], None], *, max_bytes: int = DEFAULT_MAX_BYTES
    ) -> Subscription:
        """Hand each sample's bytes to ``callback`` undecoded (for large payloads decoded later)."""
        self._checked("subscribes", key, None)
        return self._register(key, callback, "raw", max_bytes)

    def latest(self, key: str, msg_type: type[M]) -> Latest[M]:
        """A newest-only subscription to pull from (video, world state); not rate-limited."""
        self._checked("subscribes", key, msg_type.__name__)
        slot: Latest[M] = Latest(key, msg_type, self.rejections)
        self._register(key, slot, "slot")
        return slot

    def _register(self, key: str, handler: object, kind: str, extra: object = None) -> Subscription:
        with self._fanout_lock:
            fanout = self._fanouts.get(key)
            if fanout is None:
                fanout = self._fanouts[key] = _Fanout(self, key)
            return fanout.add(handler, kind, extra)

    def watch_liveliness(self, pattern: str, callback: Callable[[str, bool], None]) -> None:
        """Call ``callback(key, alive)`` for each token matching ``pattern``, present ones first."""
        self._checked("watches", pattern, None)

        def on_sample(sample: zenoh.Sample) -> None:
            self._guarded(pattern, lambda s: callback(str(s.key_expr), s.kind == zenoh.SampleKind.PUT), sample)

        self._declared.append(self.session.liveliness().declare_subscriber(pattern, on_sample, history=True))

    def serve(
        self,
        key: str,
        msg_type: type[M],
        handler: Callable[[M], Reply],
        *,
        lane: Callable[[M], Executor | None] | None = None,
    ) -> None:
        """Answer requests on ``key``; malformed ones get a Reply with ok=False and why.

        A handler runs on Zenoh's receive thread, which also carries every other sample of
        the session: a handler that may take long names a ``lane``, the executor a decoded
        request runs on (None: inline), and its Reply is sent from there when it is done.
        """
        self._checked("serves", key, msg_type.__name__)
        bucket = self._bucket(key)

        def answer(query: zenoh.Query, msg: M) -> None:
            reply = self._guarded(key, handler, msg)
            if reply is None:
                reply = Reply(ok=False, reason="internal error while handling the request")
            elif not reply.ok:
                self.rejections.add(key, reply.reason, cause="refused")
            self._reply(query, reply)

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload
            refused = self._refused_early(key, payload, msg_type.MAX_BYTES, bucket)
            if refused:
                self._reply(query, Reply(ok=False, reason=refused))
                return
            try:
                if payload is None:
                    raise WireError("request carries no payload", cause="empty")
                msg = decode(payload.to_bytes(), msg_type)
            except WireError as exc:
                self.rejections.add(key, exc)
                self._reply(query, Reply(ok=False, reason=str(exc)))
                return
            late = expired_reason(msg)
            if late:
                self.rejections.add(key, late, cause="expired")
                self._reply(query, Reply(ok=False, reason=late))
                return
            executor = None if lane is None else self._guarded(key, lane, msg)
            if executor is None:
                answer(query, msg)
                return
            try:
                executor.submit(answer, query, msg)
            except RuntimeError:  # the executor is shut down: the service is stopping
                self._reply(query, Reply(ok=False, reason=f"the {self.name} service is stopping"))

        self._declared.append(self.session.declare_queryable(key, on_query))

    def request(
        self,
        key: str,
        msg: Message,
        *,
        timeout_s: float = 2.0,
        priority: zenoh.Priority | None = None,
    ) -> Reply:
        """Send a request and wait for its Reply. No answer is a Reply with ok=False."""
        started = time.monotonic()
        replies = self.request_all(key, msg, timeout_s=timeout_s, priority=priority, everyone=False)
        if replies:
            return replies[0]
        waited_s = time.monotonic() - started
        # Zenoh ends a query early when no queryable is reachable: say which it was.
        why = (
            f"within {timeout_s} s"
            if waited_s >= 0.9 * timeout_s
            else f"(no service reachable; ended after {waited_s:.2f} s)"
        )
        return Reply(ok=False, reason=f"{NO_ANSWER}: no service answered on {key} {why}")

    def request_all(
        self,
        key: str,
        msg: Message,
        *,
        timeout_s: float = 2.0,
        priority: zenoh.Priority | None = None,
        everyone: bool = True,
    ) -> list[Reply]:
        """Send a request to every service serving ``key`` and collect their Replies.

        A request (and so its replies, which take the query's priority) goes at its key's
        priority in common/wiring.py: INTERACTIVE_HIGH or REAL_TIME, never behind video."""
        entry = self._checked("requests", key, type(msg).__name__)
        if priority is None:
            priority = entry.qos.zenoh_priority if entry is not None else zenoh.Priority.INTERACTIVE_HIGH
        replies = self.session.get(
            key,
            payload=encode(msg),
            timeout=timeout_s,
            target=zenoh.QueryTarget.ALL if everyone else zenoh.QueryTarget.BEST_MATCHING,
            # Every replier answers on the same key; the default consolidation would keep one.
            consolidation=zenoh.ConsolidationMode.NONE,
            priority=priority,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        return [self._parse_reply(key, r) for r in replies]

    def _parse_reply(self, key: str, reply: zenoh.Reply) -> Reply:
        if reply.ok is None:
            return Reply(ok=False, reason=f"{NO_ANSWER}: {reply.err.payload.to_string()} on {key}")
        try:
            return decode(reply.ok.payload.to_bytes(), Reply)
        except WireError as exc:
            self.rejections.add(key, exc)
            return Reply(ok=False, reason=f"malformed reply: {exc}")

    # --- internals -------------------------------------------------------------------

    def _checked(self, direction: str, key: str, message: str | None) -> wiring.Key | None:
        """The wiring's entry for ``key``, after checking that this service may declare it
        (raises WiringError if not). Remembered: a request checks once per key and type."""
        memo = (direction, key, message)
        if memo in self._wiring_checked:
            return self._wiring_checked[memo]
        relative = key[len(self.keys.root) + 1 :] if key.startswith(self.keys.root + "/") else key
        if self._wiring is not None:
            reason = wiring.undeclared_reason(self._wiring, direction, relative, message)
            if reason:
                raise WiringError(reason)
        entry = self._wiring_checked[memo] = wiring.key_entry(relative)
        return entry

    def _bucket(self, key: str) -> TokenBucket | None:
        limit = limit_for(self._rate_limits, key)
        return None if limit is None else TokenBucket(limit)

    def _refused_early(
        self, key: str, payload: zenoh.ZBytes | None, max_bytes: int, bucket: TokenBucket | None
    ) -> str | None:
        """Why an input is refused before it is copied or decoded (a flood, an oversized
        payload), counted; None if it may be decoded. One comparison each: floods stay cheap."""
        if bucket is not None and not bucket.take():
            reason = bucket.reason(key)
            self.rejections.add(key, reason, cause="rate")
            return reason
        too_big = oversize_reason(key, payload, max_bytes)
        if too_big:
            self.rejections.add(key, too_big, cause="size")
        return too_big

    def _guarded(self, key: str, fn: Callable[[M], object], msg: M) -> object:
        try:
            return fn(msg)
        except Exception:  # a handler bug must not kill Zenoh's thread or the service
            self.rejections.add(key, "handler raised", cause="handler")
            self.log.exception("handler for %s failed", key)
            return None

    def _reply(self, query: zenoh.Query, reply: Reply) -> None:
        if len(reply.reason) > REASON_MAX_CHARS:  # the requester must get an answer it can decode
            reply.reason = reply.reason[: REASON_MAX_CHARS - 1] + "…"
        try:
            query.reply(query.key_expr, encode(reply))
        except zenoh.ZError as exc:  # the requester may have timed out and gone
            self.log.debug("could not reply on %s: %s", query.key_expr, exc)

    def _publish_health(self) -> None:
        cpu_s, wall_s = time.process_time(), time.monotonic()
        while not self._stop.wait(1.0):
            cpu_now_s, wall_now_s = time.process_time(), time.monotonic()
            self.stats["cpu_percent"] = 100.0 * (cpu_now_s - cpu_s) / max(wall_now_s - wall_s, 1e-3)
            cpu_s, wall_s = cpu_now_s, wall_now_s
            stats = {
                k: float(v) for k, v in {**self.stats, **self.rerun.stats()}.items() if math.isfinite(v)
            }  # nothing measured yet: left out
            self._health.put(
                ServiceHealth(
                    site=self.site,
                    service=self.name,
                    rejected=dict(self.rejections.counts),
                    stats=stats,
                    notes=dict(self.notes),
                )
            )

    def close(self) -> None:
        self._stop.set()
        # The health thread may be between its wait and its put: let it finish before the
        # publisher goes (a put on an undeclared publisher raises in that thread).
        if self._health_thread is not threading.current_thread():
            self._health_thread.join(timeout=2.0)
        with self._fanout_lock:
            subscribers = [f.subscriber for f in self._fanouts.values() if f.subscriber is not None]
            self._fanouts.clear()
        for item in [*reversed(self._declared), *subscribers, *([self._token] if self._token else [])]:
            _undeclare(item)

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _undeclare(item: object, attempts: int = 5) -> None:
    """Undeclare at shutdown. A declaration another thread is using right now (a put on the
    way out, a callback running) is refused by the binding ("Already borrowed"): wait a
    moment and try again; one still busy is left to the session's close."""
    for attempt in range(attempts):
        try:
            item.undeclare()
            return
        except zenoh.ZError:
            return  # already gone with the session
        except RuntimeError:
            if attempt == attempts - 1:
                log.debug("left %r to the session's close: still in use", item)
                return
            time.sleep(0.01)


def new_request_id() -> str:
    return uuid.uuid4().hex[:16]


def wait_for(predicate: Callable[[], bool], timeout_s: float, period_s: float = 0.01) -> bool:
    """Poll ``predicate`` until true or timeout; for start-up waits on first samples."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()
