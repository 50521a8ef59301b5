"""The console's HTTP server: the page, the JSON API and the live stream.

Starlette app served by uvicorn, in the console's web-server process (not the loop's:
see :mod:`guidectl.console.process`); what it knows of the loop is a
:class:`~guidectl.console.view.LoopView`. Routes:

========================  =====  ==========================================================
``GET /``                 page   the console (``?token=...`` lets its buttons act)
``GET /api/state``        read   latest sample + settings, limits, faults, design
``GET /api/history``      read   buffered samples, ``?since=SEQ``
``GET /api/stream``       read   server-sent events: one JSON list of new samples per event
``GET /api/plot``         read   the Bokeh figures (JSON item)
``POST /api/mode``        token  ``{"mode": "off"|"manual"|"servo-centre"|"auto"}``
``POST /api/guide-point`` token  ``{"mm": 1.5}``
``POST /api/jog``         token  ``{"mm_s": -2}`` (used in manual mode)
``POST /api/deadband``    token  ``{"mm": 0.05}``
``POST /api/controller``  token  ``{"controller": "pi-lead"|"simc-pi"|"zn-pid"}``
``POST /api/log``         token  ``{"record": true|false}`` (cycle log start/stop)
``GET /api/experiments``  read   what can be started; every experiment of this console
``POST .../sweep``        token  start ``hil sweep``: ``{"experiment": ..., "points": [...]}``
``POST .../bench``        token  start ``hil bench``: ``{"scenarios": ["splice", ...]}``
``GET .../{id}``          read   status, the points (sweep) or verdicts (bench) so far
``POST .../{id}/cancel``  token  stop it (its partial result is removed)
========================  =====  ==========================================================

(``...`` is ``/api/experiments``; see :mod:`guidectl.console.experiments`: one at a
time, 409 when busy.)

Without ``allow_remote`` only requests naming a loopback host (``Host:`` header) are
served (no DNS rebinding). A state-changing request needs the session token
(``Authorization: Bearer TOKEN`` or ``?token=TOKEN``): without it 401 and nothing
changes. A bad value gets 422 with the reason (checked here, before it is forwarded,
and again by the loop's process before it applies it: one rule,
:meth:`~guidectl.console.rules.ConsoleRules.validate`). A change is answered after the
loop applied it (the reply is the new state), or 503 if the loop did not take it within
a second (it has ended or stalled).

The stream never queues per client: each client reads the view's bounded sample
buffer from its own position; a client that does not read only blocks its own
coroutine (the socket's flow control), and one that falls more than the buffer behind
skips ahead.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import socket
import threading
from collections.abc import AsyncIterator
from importlib import resources
from typing import Any

import uvicorn
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from uvicorn.protocols.http.h11_impl import H11Protocol

from guidectl.console.channel import clean
from guidectl.console.experiments import BusyError, ExperimentKind, ExperimentManager
from guidectl.console.net import check_bind, listen, new_token
from guidectl.console.plots import bode_plots, bokeh_version, bokehjs_dir, live_plots
from guidectl.console.rules import BadValueError, Command
from guidectl.console.view import LoopView
from guidectl.errors import ConfigError, GuidectlError
from guidectl.inputs import InputFileError, parse_json

__all__ = ["ConsoleServer", "check_bind", "listen", "new_token"]

log = logging.getLogger(__name__)

APPLY_TIMEOUT = 1.0
"""Seconds a change request waits for the loop to apply it."""


def _json(obj: Any, status_code: int = 200, **headers: str) -> JSONResponse:
    return JSONResponse(clean(obj), status_code=status_code, headers=headers or None)


MAX_BODY = 64 * 1024
"""Largest request body read, bytes (a command is a few dozen)."""

MAX_STREAMS = 16
"""Concurrent ``/api/stream`` clients; more get 503 (a page needs one)."""

HEADER_TIMEOUT = 5.0
"""Seconds a new connection has to send its request's headers (slowloris)."""

BODY_TIMEOUT = 5.0
"""Seconds a request has to send its body."""


class _CountedStream(StreamingResponse):
    """A stream that holds one of the server's :data:`MAX_STREAMS` places while it is
    served, whichever way it ends (even cancelled before its first chunk)."""

    def __init__(self, owner: Any, content: Any, **kw: Any) -> None:
        super().__init__(content, **kw)
        self._owner = owner

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        self._owner._streams += 1
        try:
            await super().__call__(scope, receive, send)
        finally:
            self._owner._streams -= 1


class _HeaderTimeoutH11(H11Protocol):
    """uvicorn's h11 protocol with a deadline on every request's headers: a connection that
    opens (or finishes a response) and then trickles, or never sends, the next request's
    headers is closed after :data:`HEADER_TIMEOUT`, so that hundreds of them cannot hold
    the server (slowloris). uvicorn's own keep-alive timer is cancelled by any byte."""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)  # type: ignore[arg-type]
        self._header_deadline: asyncio.TimerHandle | None = None
        self._waiting_since: object = self.cycle  # the cycle before the awaited request
        self._arm()

    def _arm(self) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
        self._waiting_since = self.cycle
        self._header_deadline = self.loop.call_later(HEADER_TIMEOUT, self._headers_too_slow)

    def _headers_too_slow(self) -> None:
        self._header_deadline = None
        if self.cycle is self._waiting_since and not self.transport.is_closing():
            self.transport.close()  # no new request's headers came in time

    def handle_events(self) -> None:
        super().handle_events()
        if self._header_deadline is not None and self.cycle is not self._waiting_since:
            self._header_deadline.cancel()  # a request has started: its headers are in
            self._header_deadline = None

    def on_response_complete(self) -> None:
        super().on_response_complete()
        # no pipelined request started (the cycle is the finished one): wait for the next
        cycle = self.cycle
        if not self.transport.is_closing() and cycle is not None and cycle.response_complete:
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None
        super().connection_lost(exc)


async def _body(request: Request) -> Any:
    """The request's JSON body, or the 413/422 answer to one that is too large, too deep
    or not JSON."""
    chunks: list[bytes] = []

    async def read() -> Response | None:
        size = 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > MAX_BODY:  # and close: the rest of the body is not read
                return _json({"error": f"body over {MAX_BODY} bytes"}, 413, Connection="close")
            chunks.append(chunk)
        return None

    try:
        refused = await asyncio.wait_for(read(), BODY_TIMEOUT)
    except TimeoutError:
        return _json(
            {"error": f"the body did not arrive within {BODY_TIMEOUT:g} s"},
            408,
            Connection="close",
        )
    if refused is not None:
        return refused
    try:
        return parse_json(b"".join(chunks) or b"null", "body")
    except InputFileError as exc:
        return _json({"error": str(exc)}, 422)
    except (ValueError, UnicodeDecodeError) as exc:
        return _json({"error": f"body is not JSON: {exc}"}, 422)


# URL path per command
_PATHS = {
    "mode": Command.MODE,
    "guide-point": Command.GUIDE_POINT,
    "jog": Command.JOG,
    "deadband": Command.DEADBAND,
    "controller": Command.CONTROLLER,
    "log": Command.RECORD,
}

# request body field per command
_FIELDS = {
    Command.MODE: "mode",
    Command.GUIDE_POINT: "mm",
    Command.JOG: "mm_s",
    Command.DEADBAND: "mm",
    Command.CONTROLLER: "controller",
    Command.RECORD: "record",
}


class ConsoleServer:
    """The console's web server in a background thread (of the web-server process).

    Parameters
    ----------
    bridge : LoopView
        The running loop, as its process reports it.
    host : str
        Address to bind (loopback unless ``allow_remote``).
    port : int
        TCP port; 0 picks a free one (see :attr:`port` after :meth:`start`).
    token : str, optional
        Session token (default: a new random one).
    allow_remote : bool
        Allow a non-loopback ``host``.
    window_s : float
        Initial trace window of the page, s.
    experiments : ExperimentManager, optional
        Runs the sweeps and bench scenarios started through the API (none: those
        requests get 404).
    sock : socket.socket, optional
        A socket already bound to ``host``:``port`` (the loop's process binds it, so that
        a port in use is refused before anything starts); owned by the server.
    """

    def __init__(
        self,
        bridge: LoopView,
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
        allow_remote: bool = False,
        window_s: float = 30.0,
        experiments: ExperimentManager | None = None,
        sock: socket.socket | None = None,
    ) -> None:
        check_bind(host, allow_remote)
        if not 0 <= port <= 65535:
            raise ConfigError(f"--port must lie in [0, 65535] (got {port})")
        if not 10 <= window_s <= 60:
            raise ConfigError(f"trace window must lie in [10, 60] s (got {window_s:g})")
        self.bridge = bridge
        self.host = host
        self.port = port
        self.token = token or new_token()
        self.window_s = window_s
        self.allow_remote = allow_remote
        # the figures are made once, here, before the loop runs (not in a request)
        gp = bridge.guide_point_mm()
        self._plot_item = {
            "item": live_plots(window_s, gp),
            "bode": bode_plots(),
            "window_s": window_s,
        }
        self.experiments = experiments
        self.app = self._make_app()
        self._server: uvicorn.Server | None = None
        self._streams = 0
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = sock
        if sock is not None:
            self.port = sock.getsockname()[1]

    # -- lifecycle ---------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The page's address with the token."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    def start(self, timeout: float = 10.0) -> None:
        """Bind (unless given a socket), start serving in a thread and wait until it
        accepts connections."""
        sock = self._sock if self._sock is not None else listen(self.host, self.port)
        self._sock = sock
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            self.app,
            log_level="warning",
            access_log=False,
            lifespan="off",
            timeout_graceful_shutdown=1,
            ws="none",
            http=_HeaderTimeoutH11,  # a client that never finishes its headers is dropped
            timeout_keep_alive=5,
            h11_max_incomplete_event_size=16 * 1024,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run,
            kwargs={"sockets": [sock]},
            name="console-http",
            daemon=True,
        )
        self._thread.start()
        ready = threading.Event()
        for _ in range(round(timeout / 0.01)):
            if self._server.started:
                ready.set()
                break
            if not self._thread.is_alive():
                break
            ready.wait(0.01)
        if not ready.is_set():
            self.stop()
            raise GuidectlError("the console's web server did not start")

    def stop(self) -> None:
        """Stop serving (idempotent)."""
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> ConsoleServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the app -----------------------------------------------------------------------
    def _authorized(self, request: Request) -> bool:
        auth = request.headers.get("authorization", "")
        given = auth[7:].strip() if auth.lower().startswith("bearer ") else None
        if given is None:
            given = request.query_params.get("token")
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())

    def _refused(self, request: Request) -> Response | None:
        """The 401 answer to a request without the token (``None``: authorized)."""
        if self._authorized(request):
            return None
        return _json(
            {"error": "a session token is needed (Authorization: Bearer TOKEN)"},
            401,
            **{"WWW-Authenticate": 'Bearer realm="guidectl console"'},
        )

    async def _page(self, request: Request) -> Response:
        html = resources.files("guidectl.console").joinpath("page.html").read_text("utf-8")
        html = html.replace("{{BOKEH_VERSION}}", bokeh_version())
        return HTMLResponse(html, headers={"Cache-Control": "no-store"})

    async def _state(self, request: Request) -> Response:
        return _json(self.bridge.state())

    async def _history(self, request: Request) -> Response:
        try:
            since = int(request.query_params.get("since", "0"))
        except ValueError:
            return _json({"error": "since must be an integer"}, 422)
        return _json(self.bridge.history(since))

    async def _plot(self, request: Request) -> Response:
        return _json(self._plot_item)

    async def _stream(self, request: Request) -> Response:
        try:
            since = int(request.query_params.get("since", "0"))
        except ValueError:
            return _json({"error": "since must be an integer"}, 422)
        bridge = self.bridge
        period = 1.0 / bridge.sample_hz
        if self._streams >= MAX_STREAMS:
            return _json(
                {"error": f"{MAX_STREAMS} streams are open; close one (or poll /api/state)"},
                503,
                **{"Retry-After": "5"},
            )

        async def events() -> AsyncIterator[str]:
            nonlocal since
            yield "retry: 1000\n\n"
            while not (self._server is not None and self._server.should_exit):
                # the samples' JSON was made once as each arrived: nothing is encoded
                # here, however many streams there are
                new = bridge.history_json(since)
                if new is not None:
                    since, text = new
                    yield f"id: {since}\ndata: {text}\n\n"
                elif bridge.finished:
                    yield "event: end\ndata: {}\n\n"
                    return
                await asyncio.sleep(period)

        return _CountedStream(
            self,
            events(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
        )

    def _change(self, command: Command) -> Any:
        """The handler of one state-changing request (``POST /api/<command>``)."""
        field = _FIELDS[command]
        bridge = self.bridge

        async def handler(request: Request) -> Response:
            if (refused := self._refused(request)) is not None:
                return refused
            body = await _body(request)
            if isinstance(body, Response):
                return body
            if not isinstance(body, dict) or field not in body:
                return _json({"error": f'body must be a JSON object with "{field}"'}, 422)
            extra = sorted(set(body) - {field})
            if extra:
                return _json({"error": f"unknown field(s): {', '.join(extra)}"}, 422)
            try:
                fut = bridge.submit(command, body[field])
            except BadValueError as exc:
                return _json({"error": str(exc)}, 422)
            try:
                await asyncio.wait_for(asyncio.wrap_future(fut), APPLY_TIMEOUT)
            except TimeoutError:
                return _json({"error": "the loop did not take the change in time"}, 503)
            except BadValueError as exc:
                return _json({"error": str(exc)}, 422)
            except GuidectlError as exc:  # the loop has ended or refused it
                return _json({"error": str(exc)}, 503)
            return _json(bridge.state())

        return handler

    # -- experiments -------------------------------------------------------------------
    def _experiments_or_404(self) -> ExperimentManager | Response:
        if self.experiments is None:
            return _json({"error": "this console runs no experiments"}, 404)
        return self.experiments

    async def _list_experiments(self, request: Request) -> Response:
        mgr = self._experiments_or_404()
        if isinstance(mgr, Response):
            return mgr
        return _json(await run_in_threadpool(mgr.listing))

    def _start_experiment(self, kind: ExperimentKind) -> Any:
        async def handler(request: Request) -> Response:
            if (refused := self._refused(request)) is not None:
                return refused
            mgr = self._experiments_or_404()
            if isinstance(mgr, Response):
                return mgr
            body = await _body(request)
            if isinstance(body, Response):
                return body
            try:
                exp = await run_in_threadpool(mgr.start, kind, body)
            except BadValueError as exc:
                return _json({"error": str(exc)}, 422)
            except BusyError as exc:
                return _json({"error": str(exc)}, 409)
            return _json(exp.snapshot(detail=False), 202, Location=f"/api/experiments/{exp.id}")

        return handler

    async def _experiment(self, request: Request) -> Response:
        mgr = self._experiments_or_404()
        if isinstance(mgr, Response):
            return mgr
        exp = mgr.get(request.path_params["exp_id"])
        if exp is None:
            return _json({"error": f"no experiment {request.path_params['exp_id']!r}"}, 404)
        return _json(await run_in_threadpool(exp.snapshot))

    async def _cancel_experiment(self, request: Request) -> Response:
        if (refused := self._refused(request)) is not None:
            return refused
        mgr = self._experiments_or_404()
        if isinstance(mgr, Response):
            return mgr
        exp_id = request.path_params["exp_id"]
        if mgr.get(exp_id) is None:
            return _json({"error": f"no experiment {exp_id!r}"}, 404)
        try:
            exp = mgr.cancel(exp_id)
        except BusyError as exc:
            return _json({"error": str(exc)}, 409)
        return _json(exp.snapshot(detail=False))

    def _make_app(self) -> Starlette:
        routes = [
            Route("/", self._page),
            Route("/api/state", self._state),
            Route("/api/history", self._history),
            Route("/api/plot", self._plot),
            Route("/api/stream", self._stream),
            *(
                Route(f"/api/{path}", self._change(command), methods=["POST"])
                for path, command in _PATHS.items()
            ),
            Route("/api/experiments", self._list_experiments),
            Route(
                "/api/experiments/sweep",
                self._start_experiment(ExperimentKind.SWEEP),
                methods=["POST"],
            ),
            Route(
                "/api/experiments/bench",
                self._start_experiment(ExperimentKind.BENCH),
                methods=["POST"],
            ),
            Route("/api/experiments/{exp_id}", self._experiment),
            Route("/api/experiments/{exp_id}/cancel", self._cancel_experiment, methods=["POST"]),
            Mount("/static/bokeh", StaticFiles(directory=bokehjs_dir()), name="bokehjs"),
            Mount(
                "/static/console",
                StaticFiles(packages=[("guidectl.console", "static")]),
                name="console",
            ),
        ]
        middleware = []
        if not self.allow_remote:
            # a page of another site that rebinds its name to 127.0.0.1 gets 400, not data
            hosts = ["127.0.0.1", "localhost", "::1", "[::1]"]
            middleware.append(Middleware(TrustedHostMiddleware, allowed_hosts=hosts))
        return Starlette(routes=routes, middleware=middleware)
