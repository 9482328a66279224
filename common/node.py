"""One service's presence on Zenoh: liveliness, typed publish/subscribe/request, rejections.

Every farside service builds one ``Node`` in its ``main`` and declares through it, so
every receiver handles bad input the same way: the message is dropped, counted under
"<key>: <cause>", logged once per cause, and a request is answered with the reason.
Before anything is copied or decoded, a payload over its type's ``MAX_BYTES`` and a
message beyond its key's rate limit (``common.limits``) are refused the same way.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from typing import Generic, TypeVar

import zenoh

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


class Outlet(Generic[M]):
    """A typed publisher that numbers what it sends."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self._publisher = publisher
        self._seq = 0
        self._lock = threading.Lock()

    def put(self, msg: M) -> None:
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

    def _on_sample(self, sample: zenoh.Sample) -> None:
        too_big = oversize_reason(self._key, sample.payload, self._type.MAX_BYTES)
        if too_big:
            self._rejections.add(self._key, too_big, cause="size")
            return
        with self._cond:
            if self._payload is not None:
                self.overwritten += 1
            self._payload = sample.payload.to_bytes()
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


class Node:
    """A service's Zenoh declarations. Close it (or use ``with``) to undeclare everything."""

    def __init__(self, session: zenoh.Session, *, keys: Keys, site: str, name: str, rerun: RerunLog | None = None) -> None:
        self.session, self.keys, self.site, self.name = session, keys, site, name
        self.log = logging.getLogger(f"farside.{site}.{name}")
        self.rejections = Rejections(self.log)
        self.stats: dict[str, float] = {}
        self.rerun = rerun if rerun is not None else RerunLog.off()  # this process's Rerun logging
        self._rate_limits = rate_limits(keys)
        self._declared: list[object] = []
        self._token = session.liveliness().declare_token(keys.alive(site, name))
        self._health = self.publisher(keys.health(site, name))
        self._stop = threading.Event()
        self._health_thread = threading.Thread(target=self._publish_health, name=f"{name}-health", daemon=True)
        self._health_thread.start()

    # --- declarations ----------------------------------------------------------------

    def publisher(
        self,
        key: str,
        *,
        priority: zenoh.Priority = zenoh.Priority.DATA,
        express: bool = False,
        drop: bool = True,
    ) -> Outlet:
        """``drop`` picks DROP congestion control (state, frames) over BLOCK (must-arrive)."""
        pub = self.session.declare_publisher(
            key,
            priority=priority,
            express=express,
            congestion_control=zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK,
        )
        self._declared.append(pub)
        return Outlet(pub)

    def subscribe(self, key: str, msg_type: type[M], callback: Callable[[M], None]) -> None:
        """Decode each sample and hand it to ``callback`` on Zenoh's thread."""
        bucket = self._bucket(key)

        def on_sample(sample: zenoh.Sample) -> None:
            if self._refused_early(key, sample.payload, msg_type.MAX_BYTES, bucket):
                return
            try:
                msg = decode(sample.payload.to_bytes(), msg_type)
            except WireError as exc:
                self.rejections.add(key, exc)
                return
            late = expired_reason(msg)
            if late:  # never act on a command late (e.g. queued behind a dead link)
                self.rejections.add(key, late, cause="expired")
                return
            self._guarded(key, callback, msg)

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_raw(self, key: str, callback: Callable[[bytes], None], *, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        """Hand each sample's bytes to ``callback`` undecoded (for large payloads decoded later)."""
        bucket = self._bucket(key)

        def on_sample(sample: zenoh.Sample) -> None:
            if not self._refused_early(key, sample.payload, max_bytes, bucket):
                self._guarded(key, callback, sample.payload.to_bytes())

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def latest(self, key: str, msg_type: type[M]) -> Latest[M]:
        """A newest-only subscription to pull from (video, world state)."""
        slot: Latest[M] = Latest(key, msg_type, self.rejections)
        self._declared.append(self.session.declare_subscriber(key, slot._on_sample))
        return slot

    def watch_liveliness(self, pattern: str, callback: Callable[[str, bool], None]) -> None:
        """Call ``callback(key, alive)`` for each token matching ``pattern``, present ones first."""

        def on_sample(sample: zenoh.Sample) -> None:
            self._guarded(pattern, lambda s: callback(str(s.key_expr), s.kind == zenoh.SampleKind.PUT), sample)

        self._declared.append(self.session.liveliness().declare_subscriber(pattern, on_sample, history=True))

    def serve(self, key: str, msg_type: type[M], handler: Callable[[M], Reply]) -> None:
        """Answer requests on ``key``; malformed ones get a Reply with ok=False and why."""
        bucket = self._bucket(key)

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
            reply = self._guarded(key, handler, msg)
            if reply is None:
                reply = Reply(ok=False, reason="internal error while handling the request")
            elif not reply.ok:
                self.rejections.add(key, reply.reason, cause="refused")
            self._reply(query, reply)

        self._declared.append(self.session.declare_queryable(key, on_query))

    def request(self, key: str, msg: Message, *, timeout_s: float = 2.0,
                priority: zenoh.Priority = zenoh.Priority.DATA) -> Reply:
        """Send a request and wait for its Reply. No answer is a Reply with ok=False."""
        started = time.monotonic()
        replies = self.request_all(key, msg, timeout_s=timeout_s, priority=priority, everyone=False)
        if replies:
            return replies[0]
        waited_s = time.monotonic() - started
        # Zenoh ends a query early when no queryable is reachable: say which it was.
        why = f"within {timeout_s} s" if waited_s >= 0.9 * timeout_s else f"(no service reachable; ended after {waited_s:.2f} s)"
        return Reply(ok=False, reason=f"{NO_ANSWER}: no service answered on {key} {why}")

    def request_all(self, key: str, msg: Message, *, timeout_s: float = 2.0,
                    priority: zenoh.Priority = zenoh.Priority.DATA, everyone: bool = True) -> list[Reply]:
        """Send a request to every service serving ``key`` and collect their Replies."""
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

    def _bucket(self, key: str) -> TokenBucket | None:
        limit = limit_for(self._rate_limits, key)
        return None if limit is None else TokenBucket(limit)

    def _refused_early(self, key: str, payload: zenoh.ZBytes | None, max_bytes: int,
                       bucket: TokenBucket | None) -> str | None:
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
        while not self._stop.wait(1.0):
            stats = {k: float(v) for k, v in {**self.stats, **self.rerun.stats()}.items() if math.isfinite(v)}  # nothing measured yet: left out
            self._health.put(ServiceHealth(site=self.site, service=self.name, rejected=dict(self.rejections.counts), stats=stats))

    def close(self) -> None:
        self._stop.set()
        # The health thread may be between its wait and its put: let it finish before the
        # publisher goes (a put on an undeclared publisher raises in that thread).
        if self._health_thread is not threading.current_thread():
            self._health_thread.join(timeout=2.0)
        for item in reversed(self._declared):
            try:
                item.undeclare()
            except zenoh.ZError:
                pass  # already gone with the session
        self._token.undeclare()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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
