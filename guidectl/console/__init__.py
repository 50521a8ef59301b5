"""``guidectl console``: the guide loop with a local web page and an HTTP API.

* :mod:`guidectl.console.bridge` -- the one adapter to :class:`~guidectl.loop.engine.GuideLoop`
  (commands in, decimated samples out; never blocks the cycle);
* :mod:`guidectl.console.server` -- Starlette + uvicorn in its own thread: the page, the
  JSON API, the server-sent-event stream, the session token;
* :mod:`guidectl.console.plots` -- the Bokeh figures (BokehJS served from the bokeh wheel).
"""

from guidectl.console.bridge import BadValueError, ConsoleBridge
from guidectl.console.server import ConsoleServer

__all__ = ["BadValueError", "ConsoleBridge", "ConsoleServer"]
