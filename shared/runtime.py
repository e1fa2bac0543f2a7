"""The service base every node uses: one Zenoh session, typed publishers / subscribers / queryables.

What a node gets from :class:`Service`:

* one Zenoh session built from :class:`~shared.settings.CommonSettings` (``shared.settings.zenoh_config``);
* :meth:`Service.subscribe`: a bounded queue per subscription drained by a worker thread, so a slow
  handler never blocks the bus; when full the oldest sample is dropped *and counted*; malformed or
  oversized payloads are counted and logged, never raised;
* :meth:`Service.queryable`: requests decoded and handled on worker threads; a handler returns a reply
  message or raises :class:`ServiceError`; malformed, oversized or wrongly-encoded requests get a typed
  :class:`~shared.messages.ErrorReply`, unexpected exceptions an ``internal`` one; the service keeps serving;
* :meth:`Service.publisher` and :meth:`Service.query` (client side: typed reply or :class:`RemoteError` /
  :class:`ServiceTimeout`); every queryable is also served at its replica key
  (:func:`shared.keys.replica_key`), so a caller that tracks the live instances (:meth:`Service.live_set`)
  can spread queries over replicas instead of Zenoh's one best match;
* a liveliness token ``gsm/v1/alive/<service>/<instance>`` and a health queryable with counters;
* supervised workers: a handler's exception never ends its worker (counted, logged, a query answered
  with an ErrorReply); a worker that ends anyway (``SystemExit`` and other non-``Exception`` errors, a
  bug in the loop) is restarted, and health says ``unhealthy`` with the reason until it has run
  ``worker_recovery_s`` without dying again;
* :meth:`Service.run`: blocks until SIGTERM / SIGINT, then stops taking work (``on_stopping`` hooks end
  loops that would start more), lets in-flight work finish (``shutdown_grace_s``; what is still queued
  then is counted, a queued query answered ``shutting_down``), runs the ``on_stop`` hooks (flush
  state), closes the session; exit code 0.

Pure logic never imports this module; ``services/<name>/node.py`` is the only place that does.
"""

from __future__ import annotations

import collections
import logging
import os
import re
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Generic, TypeVar

import zenoh

from shared import codec, keys
from shared.messages import Empty, ErrorCode, ErrorReply, HealthStatus, Message
from shared.settings import CommonSettings, zenoh_config

__version__ = "0.1.0"
log = logging.getLogger("gsm.runtime")
M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)


class ServiceError(Exception):
    """Raised by a query handler to answer with a typed error."""

    def __init__(self, code: ErrorCode | str, reason: str):
        super().__init__(reason)
        self.code = ErrorCode(code)
        self.reason = reason


class RemoteError(Exception):
    """A query was answered with an :class:`ErrorReply`."""

    def __init__(self, reply: ErrorReply):
        super().__init__(f"{reply.code.value}: {reply.reason}")
        self.reply = reply


class ServiceTimeout(Exception):
    """No reply came within the timeout (nobody serves the key, or it is too slow)."""


class Unserved(ServiceTimeout):
    """The query ended early without a reply: no queryable (any more) matches the key."""


def encoding_of(cls: type[Message]) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(codec.schema_of(cls))


def check_encoding(encoding: zenoh.Encoding, expected: type[Message]) -> None:
    """Raise :class:`codec.CodecError` unless ``encoding`` names ``expected`` at our version."""
    text = str(encoding)
    base, _, schema = text.partition(";")
    if base != "application/octet-stream" or not schema:
        raise codec.CodecError(f"encoding {text!r} is not application/octet-stream;{codec.schema_of(expected)}")
    name, version = codec.parse_schema(schema)
    if name != expected.msg_type or version != expected.msg_version:
        raise codec.CodecError(f"encoding names {name}/{version}, expected {codec.schema_of(expected)}")


class Counters:
    """Thread-safe named counters, reported by the health queryable."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: collections.Counter[str] = collections.Counter()

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def get(self, name: str) -> int:
        with self._lock:
            return self._c[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


class BoundedQueue:
    """A FIFO of at most ``maxsize`` items; ``put`` drops the oldest when full and says so."""

    def __init__(self, maxsize: int):
        if maxsize < 1:
            raise ValueError("queue size must be >= 1")
        self._dq: collections.deque = collections.deque()
        self.maxsize = maxsize
        self._cv = threading.Condition()
        self._busy = 0
        self.closed = False

    def put(self, item: Any) -> bool:
        """Append ``item``; returns False if an older item had to be dropped to make room."""
        with self._cv:
            dropped = len(self._dq) >= self.maxsize
            if dropped:
                self._dq.popleft()
            self._dq.append(item)
            self._cv.notify()
            return not dropped

    def get(self, timeout: float | None = None) -> Any | None:
        with self._cv:
            end = None if timeout is None else time.monotonic() + timeout
            while not self._dq and not self.closed:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cv.wait(left)
            if not self._dq:
                return None
            self._busy += 1
            return self._dq.popleft()

    def task_done(self) -> None:
        with self._cv:
            self._busy -= 1
            self._cv.notify_all()

    def __len__(self) -> int:
        with self._cv:
            return len(self._dq)

    def idle(self) -> bool:
        with self._cv:
            return not self._dq and self._busy == 0

    def close(self) -> list[Any]:
        """Take no more items; returns (and removes) those still queued."""
        with self._cv:
            self.closed = True
            left = list(self._dq)
            self._dq.clear()
            self._cv.notify_all()
            return left


@dataclass
class QueryContext:
    """What a query handler may want besides the request: the concrete key and selector parameters."""

    key_expr: str
    parameters: str
    received_ns: int = field(default_factory=time.time_ns)


class TypedPublisher(Generic[M]):
    def __init__(self, service: "Service", key_expr: str, msg_type: type[M], pub: Any):
        self.key_expr, self.msg_type, self._pub, self._service = key_expr, msg_type, pub, service

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key_expr} publishes {self.msg_type.msg_type}, got {type(msg).__name__}")
        self._pub.put(codec.encode(msg))
        self._service.counters.inc(f"pub.{self.msg_type.msg_type}")


@dataclass
class _Worker:
    """One supervised worker thread: ``loop`` runs until its queue closes."""

    name: str
    loop: Callable[[], None]
    thread: threading.Thread | None = None
    deaths: int = 0
    died_at: float | None = None  # time.monotonic() of the last death
    reason: str = ""
    restart_at: float = 0.0


class Service:
    """Base of every GauScoreMap node (see the module docstring)."""

    SUPERVISE_S = 0.2  # how often dead workers are looked for

    def __init__(self, name: str, settings: CommonSettings | None = None, instance: str | None = None):
        self.name = keys.check_chunk(name, "service name")
        self.settings = settings or CommonSettings()
        raw = instance or f"{socket.gethostname()}-{os.getpid()}"
        self.instance = re.sub(r"[^a-z0-9_.-]", "-", raw.lower())[:64]
        self.counters = Counters()
        self.state = "starting"
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._stop_hooks: list[Callable[[], None]] = []
        self._stopping_hooks: list[Callable[[], None]] = []
        self._leftover: dict[str, Callable[[Any], None]] = {}  # queue name -> what to do with an item left at stop
        self._detail_fns: list[Callable[[], dict[str, Any]]] = []
        self._queues: dict[str, BoundedQueue] = {}
        self._workers: list[_Worker] = []
        self._workers_lock = threading.Lock()
        self._supervisor: threading.Thread | None = None
        self._declared: list[Any] = []
        self._publishers: list[Any] = []
        self.session: zenoh.Session | None = None
        self._token = None

    # ------------------------------------------------------------------------------------ lifecycle
    def open(self) -> "Service":
        """Open the Zenoh session, declare liveliness and the health queryable."""
        if self.session is not None:
            return self
        self.session = zenoh.open(zenoh_config(self.settings))
        self._token = self.session.liveliness().declare_token(
            keys.key("service.alive", service=self.name, instance=self.instance)
        )
        health_key = keys.key("service.health", service=self.name, instance=self.instance)
        self._declared.append(self.session.declare_queryable(health_key, self._on_health))
        self._supervisor = threading.Thread(target=self._supervise, name=f"{self.name}-supervisor", daemon=True)
        self._supervisor.start()
        log.info("service open", extra={"service": self.name, "instance": self.instance})
        return self

    def ready(self) -> None:
        """Mark the service ready (health says so) once its declarations are in place."""
        self.state = "ready"

    def on_stop(self, fn: Callable[[], None]) -> None:
        """Register a hook run at shutdown after in-flight work finished (flush state here)."""
        self._stop_hooks.append(fn)

    def on_stopping(self, fn: Callable[[], None]) -> None:
        """Register a hook run as soon as shutdown begins, before in-flight work drains: end loops that
        would start new work (e.g. a driving loop); its time counts toward ``shutdown_grace_s``."""
        self._stopping_hooks.append(fn)

    def add_health_detail(self, fn: Callable[[], dict[str, Any]]) -> None:
        self._detail_fns.append(fn)

    def request_stop(self, *_: Any) -> None:
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def run(self, install_signals: bool = True) -> int:
        """Serve until SIGTERM / SIGINT (or :meth:`request_stop`), then shut down cleanly. Returns 0."""
        self.open()
        if install_signals and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self.request_stop)
            signal.signal(signal.SIGINT, self.request_stop)
        self.ready()
        while not self._stop.wait(0.2):
            pass
        self.shutdown()
        return 0

    def shutdown(self) -> None:
        """Stop taking work, let in-flight work finish within the grace period, flush, close."""
        self._stop.set()
        self.state = "stopping"
        log.info("stopping", extra={"service": self.name})
        # Not alive any more (callers look elsewhere, and a key it no longer serves is not "unknown"),
        # then no new samples or queries: undeclare first (the health queryable goes too).
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._token = None
        for d in self._declared:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
        self._declared.clear()
        deadline = time.monotonic() + self.settings.shutdown_grace_s
        self._run_hooks(self._stopping_hooks, "stopping hook")
        while time.monotonic() < deadline and not all(q.idle() for q in self._queues.values()):
            time.sleep(0.02)
        for name, q in self._queues.items():
            for item in q.close():  # past the grace period: counted (a query answered), not handled
                self._leftover[name](item)
        with self._workers_lock:
            threads = [w.thread for w in self._workers if w.thread is not None]
        for t in threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()) + 0.1)
        self._run_hooks(self._stop_hooks, "stop hook")
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001 - the process is leaving anyway: exit 0 after a clean flush
                log.warning("closing the session failed", exc_info=True, extra={"service": self.name})
            self.session = None
        log.info("stopped", extra={"service": self.name, "counters": self.counters.snapshot()})

    def _run_hooks(self, hooks: list[Callable[[], None]], what: str) -> None:
        for hook in hooks:
            try:
                hook()
            except Exception:  # noqa: BLE001 - the other hooks still run (flush what can be flushed)
                log.exception(f"{what} failed", extra={"service": self.name})

    def __enter__(self) -> "Service":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        if self.session is not None:
            self.shutdown()

    # ---------------------------------------------------------------------------------- supervision
    def _start_worker(self, name: str, loop: Callable[[], None]) -> None:
        w = _Worker(name, loop)
        with self._workers_lock:
            self._workers.append(w)
            self._launch(w)

    def _new_queue(self, kind: str, what: str, key_expr, name: str | None, size: int) -> tuple[str, BoundedQueue]:
        """The counters' name (default: the key's last chunk) and the queue of a new ``kind``
        (sub | query) endpoint on ``key_expr``; a name already in use is refused."""
        assert self.session is not None, "open() first"
        name = name or str(key_expr).rsplit("/", 1)[-1]
        if f"{kind}.{name}" in self._queues:
            raise ValueError(f"{what} name {name!r} already used: pass name=")
        q = BoundedQueue(size)
        self._queues[f"{kind}.{name}"] = q
        return name, q

    def _start_consumer(self, name: str, q: BoundedQueue, handle: Callable[[Any], None]) -> None:
        """A worker that hands each item of ``q`` to ``handle`` until ``q`` is closed."""
        def work() -> None:
            while True:
                item = q.get(timeout=0.5)
                if item is None:
                    if q.closed:
                        return
                    continue
                try:
                    handle(item)
                finally:
                    q.task_done()

        self._start_worker(name, work)

    def _launch(self, w: _Worker) -> None:
        w.thread = threading.Thread(target=self._run_worker, args=(w,), name=w.name, daemon=True)
        w.thread.start()

    def _run_worker(self, w: _Worker) -> None:
        try:
            w.loop()
            if self.stopping:
                return
            reason = "its loop returned"
        except BaseException as exc:  # noqa: BLE001 - recorded; the supervisor restarts the worker
            reason = f"{type(exc).__name__}: {str(exc)[:300]}"
            log.error("worker died", exc_info=True, extra={"worker": w.name})
        with self._workers_lock:
            w.deaths += 1
            w.died_at = time.monotonic()
            w.reason = f"worker {w.name} died ({reason})"
            w.restart_at = w.died_at + min(5.0, 0.05 * 2 ** min(w.deaths, 7))  # back off a crash loop
        self.counters.inc("workers.died")

    def _supervise(self) -> None:
        while not self._stop.wait(self.SUPERVISE_S):
            now = time.monotonic()
            with self._workers_lock:
                for w in self._workers:
                    if w.thread is not None and not w.thread.is_alive() and now >= w.restart_at and not self.stopping:
                        self._launch(w)
                        self.counters.inc("workers.restarted")
                        log.warning("worker restarted", extra={"worker": w.name, "deaths": w.deaths})

    def unhealthy_reason(self) -> str | None:
        """Why the service is unhealthy (a worker died less than ``worker_recovery_s`` ago), or None."""
        now, hold = time.monotonic(), self.settings.worker_recovery_s
        with self._workers_lock:
            bad = [w for w in self._workers if w.died_at is not None and
                   (now - w.died_at < hold or w.thread is None or not w.thread.is_alive())]
            return "; ".join(f"{w.reason}, {w.deaths} time(s)" for w in bad) or None

    # ------------------------------------------------------------------------------------- health
    def health(self) -> HealthStatus:
        detail: dict[str, Any] = {}
        for fn in self._detail_fns:
            try:
                detail.update(fn())
            except Exception as exc:  # noqa: BLE001 - health must answer regardless
                detail["detail_error"] = str(exc)
        reason = self.unhealthy_reason() if self.state == "ready" else None
        return HealthStatus(
            service=self.name, instance=self.instance, version=__version__, pid=os.getpid(),
            state="unhealthy" if reason else self.state, reason=reason, uptime_s=time.monotonic() - self._t0,
            counters=self.counters.snapshot(), queues={k: len(q) for k, q in self._queues.items()}, detail=detail,
        )

    def _on_health(self, query: zenoh.Query) -> None:
        try:
            query.reply(query.key_expr, codec.encode(self.health()), encoding=encoding_of(HealthStatus))
        finally:
            query.drop()

    # --------------------------------------------------------------------------------- publishers
    def publisher(self, key_expr: str, msg_type: type[M], *, block: bool = True) -> TypedPublisher[M]:
        """A typed publisher. ``block=True`` (reliable, congestion control BLOCK) never drops a sample."""
        assert self.session is not None, "open() first"
        pub = self.session.declare_publisher(
            key_expr,
            encoding=encoding_of(msg_type),
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._publishers.append(pub)
        return TypedPublisher(self, key_expr, msg_type, pub)

    # -------------------------------------------------------------------------------- subscribers
    def subscribe(
        self,
        key_expr: str,
        msg_type: type[M],
        handler: Callable[[M], None],
        *,
        queue_size: int = 16,
        name: str | None = None,
    ) -> BoundedQueue:
        """Deliver decoded ``msg_type`` samples to ``handler`` on a worker thread.

        Counters (``sub.<name>.received|dropped|malformed|handled|handler_errors``, ``name`` defaulting
        to the key's last chunk) say what happened to every sample: none vanishes silently.
        """
        name, q = self._new_queue("sub", "subscription", key_expr, name, queue_size)
        self._leftover[f"sub.{name}"] = lambda _: self.counters.inc(f"sub.{name}.dropped_at_stop")
        limit = self.settings.max_message_bytes

        def on_sample(sample: zenoh.Sample) -> None:
            self.counters.inc(f"sub.{name}.received")
            # Keep the zenoh thread short: the copy out of ZBytes happens on the worker.
            if not q.put((sample.encoding, sample.payload)):
                self.counters.inc(f"sub.{name}.dropped")

        self._start_consumer(f"{self.name}-sub-{name}", q,
                             lambda item: self._handle_sample(item, msg_type, handler, name, limit))
        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))
        return q

    def _handle_sample(self, item, msg_type, handler, name, limit) -> None:
        enc, zbytes = item
        try:
            check_encoding(enc, msg_type)
            msg = codec.decode(zbytes.to_bytes(), msg_type, max_bytes=limit)
        except codec.CodecError as exc:
            self.counters.inc(f"sub.{name}.malformed")
            log.warning("malformed sample", extra={"sub": name, "reason": str(exc)})
            return
        try:
            handler(msg)
            self.counters.inc(f"sub.{name}.handled")
        except BaseException as exc:  # noqa: BLE001 - counted; the subscription keeps going
            self.counters.inc(f"sub.{name}.handler_errors")
            log.exception("subscription handler failed", extra={"sub": name})
            if not isinstance(exc, Exception):
                raise  # SystemExit & co. end the worker, as Python means them to: the supervisor restarts it

    # -------------------------------------------------------------------------------- queryables
    def queryable(
        self,
        key_expr: str,
        request_type: type[M],
        handler: Callable[[M, QueryContext], Message],
        *,
        workers: int = 1,
        queue_size: int = 32,
        name: str | None = None,
    ) -> None:
        """Serve ``key_expr``: decode ``request_type``, call ``handler(request, ctx)``, reply.

        A request that cannot be decoded, is too large or has the wrong encoding is answered with an
        ErrorReply right away; a full queue answers ``unavailable``; a handler's :class:`ServiceError`
        becomes its typed error, any other exception an ``internal`` error (logged). Never a crash.
        """
        name, q = self._new_queue("query", "queryable", key_expr, name, queue_size)
        limit = self.settings.max_message_bytes

        def reply_error(query: zenoh.Query, code: ErrorCode, reason: str, request_id: str | None = None) -> None:
            err = ErrorReply(code=code, reason=reason[:4000], service=self.name, request_id=request_id)
            try:
                query.reply_err(codec.encode(err), encoding=encoding_of(ErrorReply))
            except Exception:  # noqa: BLE001 - the querier is gone or timed out: nobody to tell
                log.warning("could not send an error reply", exc_info=True, extra={"query": name})
            finally:
                query.drop()

        def on_query(query: zenoh.Query) -> None:
            self.counters.inc(f"query.{name}.received")
            if self.stopping:
                reply_error(query, ErrorCode.shutting_down, f"{self.name} is shutting down")
                return
            if len(q) >= q.maxsize:
                self.counters.inc(f"query.{name}.busy")
                reply_error(query, ErrorCode.unavailable, f"{self.name} is busy ({q.maxsize} requests queued)")
                return
            q.put(query)

        def leftover(query: zenoh.Query) -> None:
            self.counters.inc(f"query.{name}.dropped_at_stop")
            reply_error(query, ErrorCode.shutting_down, f"{self.name} is shutting down")

        self._leftover[f"query.{name}"] = leftover

        for i in range(workers):
            self._start_consumer(f"{self.name}-query-{name}-{i}", q, lambda query: self._handle_query(
                query, request_type, handler, name, limit, reply_error))
        self._declared.append(self.session.declare_queryable(key_expr, on_query, complete=True))
        self._declared.append(self.session.declare_queryable(keys.replica_key(key_expr, self.instance), on_query,
                                                             complete=True))

    def _handle_query(self, query, request_type, handler, name, limit, reply_error) -> None:
        payload = query.payload
        if request_type is Empty and (payload is None or len(payload.to_bytes()) == 0):
            req: Message = Empty()
        else:
            if payload is None:
                self.counters.inc(f"query.{name}.malformed")
                return reply_error(query, ErrorCode.malformed, f"{name} query carries no payload")
            raw = payload.to_bytes()
            if len(raw) > limit:
                self.counters.inc(f"query.{name}.malformed")
                return reply_error(query, ErrorCode.too_large, f"payload of {len(raw)} bytes exceeds {limit}")
            try:
                if query.encoding is not None:
                    check_encoding(query.encoding, request_type)
            except codec.CodecError as exc:
                self.counters.inc(f"query.{name}.malformed")
                return reply_error(query, ErrorCode.unsupported_encoding, str(exc))
            try:
                req = codec.decode(raw, request_type, max_bytes=limit)
            except codec.CodecError as exc:
                self.counters.inc(f"query.{name}.malformed")
                return reply_error(query, ErrorCode.malformed, str(exc))
        rid = getattr(req, "request_id", None)
        ctx = QueryContext(key_expr=str(query.key_expr), parameters=str(query.parameters))
        try:
            out = handler(req, ctx)
            if not isinstance(out, Message):
                raise TypeError(f"the {name} handler returned {type(out).__name__}, not a message")
            payload = codec.encode(out)
        except ServiceError as exc:
            self.counters.inc(f"query.{name}.errors")
            return reply_error(query, exc.code, exc.reason, rid)
        except BaseException as exc:  # noqa: BLE001 - a bug answers as such and the service keeps serving
            self.counters.inc(f"query.{name}.internal_errors")
            log.exception("query handler failed", extra={"query": name})
            reply_error(query, ErrorCode.internal, f"{type(exc).__name__}: {exc}", rid)
            if not isinstance(exc, Exception):
                raise  # SystemExit & co. end the worker, as Python means them to: the supervisor restarts it
            return
        try:
            query.reply(query.key_expr, payload, encoding=encoding_of(type(out)))
            self.counters.inc(f"query.{name}.answered")
        except Exception:  # noqa: BLE001 - the querier is gone or timed out
            self.counters.inc(f"query.{name}.reply_failed")
            log.warning("could not send a reply", exc_info=True, extra={"query": name})
        finally:
            query.drop()

    # ------------------------------------------------------------------------------------- client
    def query(self, key_expr: str, request: Message, reply_type: type[R], timeout: float | None = None,
              instance: str | None = None) -> R:
        """Query whoever serves ``key_expr`` (Zenoh's best match), or the named ``instance`` only."""
        assert self.session is not None, "open() first"
        if instance is not None:
            key_expr = keys.replica_key(key_expr, instance)
        return query(self.session, key_expr, request, reply_type, timeout or self.settings.query_timeout_s)

    def live_set(self, service: str) -> "LiveSet":
        """The live instances of ``service``, kept current by a liveliness subscriber."""
        assert self.session is not None, "open() first"
        ls = LiveSet(service)
        self._declared.append(self.session.liveliness().declare_subscriber(
            keys.key("service.alive", service=service, instance="*"), ls.on_sample, history=True))
        return ls

    def alive(self, service: str = "*") -> list[tuple[str, str]]:
        assert self.session is not None, "open() first"
        return alive(self.session, service)

    def health_of_all(self, service: str = "*", timeout: float = 1.0) -> list[HealthStatus]:
        """The health of every instance of ``service`` that answers within ``timeout`` seconds."""
        assert self.session is not None, "open() first"
        out = []
        for reply in self.session.get(keys.key("service.health", service=service, instance="*"), payload=b"",
                                      encoding=encoding_of(Empty), timeout=timeout, target=zenoh.QueryTarget.ALL):
            if reply.ok is not None:
                try:
                    out.append(codec.decode(reply.ok.payload.to_bytes(), HealthStatus))
                except codec.CodecError:
                    log.warning("unreadable health reply", extra={"key": str(reply.ok.key_expr)})
        return out


def liveliness_change(sample: zenoh.Sample, name: str) -> tuple[dict[str, str], bool] | None:
    """A liveliness sample of the key ``name`` (:mod:`shared.keys`): its fields and whether the token
    appeared (True) or went away (False); None for a key of another shape."""
    try:
        f = keys.fields_of(name, str(sample.key_expr))
    except ValueError:
        return None
    return f, sample.kind != zenoh.SampleKind.DELETE


class LiveSet:
    """Instances of one service whose liveliness tokens are up (fed by :meth:`Service.live_set`), and a
    round-robin pick over them for callers that spread load across replicas."""

    def __init__(self, service: str):
        self.service = service
        self._live: set[str] = set()
        self._lock = threading.Lock()
        self._turn = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        if (seen := liveliness_change(sample, "service.alive")) is None:
            return
        f, alive = seen
        with self._lock:
            if alive:
                self._live.add(f["instance"])
            else:
                self._live.discard(f["instance"])

    def instances(self) -> list[str]:
        with self._lock:
            return sorted(self._live)

    def next(self) -> str | None:
        """The next live instance in turn, or None when none is known."""
        with self._lock:
            if not self._live:
                return None
            live = sorted(self._live)
            self._turn = (self._turn + 1) % len(live)
            return live[self._turn]


def query(session: zenoh.Session, key_expr: str, request: Message, reply_type: type[R], timeout: float = 10.0) -> R:
    """Send ``request`` to whoever serves ``key_expr``; the first reply wins.

    Returns the typed reply; raises :class:`RemoteError` for an ErrorReply, :class:`ServiceTimeout`
    when nothing answers within ``timeout`` seconds (:class:`Unserved` when the query ended early: nothing
    serves the key), :class:`codec.CodecError` for a garbled reply.
    """
    t0 = time.monotonic()
    replies = session.get(
        key_expr,
        payload=b"" if isinstance(request, Empty) else codec.encode(request),
        encoding=encoding_of(type(request)),
        timeout=timeout,
        target=zenoh.QueryTarget.BEST_MATCHING,
    )
    for reply in replies:
        if reply.ok is not None:
            return codec.decode(reply.ok.payload.to_bytes(), reply_type)
        raw = reply.err.payload.to_bytes()
        try:
            err = codec.decode(raw, ErrorReply)
        except codec.CodecError:
            # Not one of ours: zenoh itself answers "Timeout" when a queryable is too slow.
            raise ServiceTimeout(f"{key_expr}: {raw[:200].decode(errors='replace')} after {timeout:.1f} s") from None
        raise RemoteError(err)
    if time.monotonic() - t0 < 0.5 * timeout:
        raise Unserved(f"nothing serves {key_expr}")
    raise ServiceTimeout(f"no reply on {key_expr} within {timeout:.1f} s")


def alive(session: zenoh.Session, service: str = "*") -> list[tuple[str, str]]:
    """``(service, instance)`` of every live instance (liveliness tokens)."""
    out = []
    for reply in session.liveliness().get(keys.key("service.alive", service=service, instance="*"), timeout=1.0):
        if reply.ok is not None:
            f = keys.fields_of("service.alive", str(reply.ok.key_expr))
            out.append((f["service"], f["instance"]))
    return sorted(out)


