"""``guidectl console``: the guide loop with a local web page and an HTTP API.

Two processes. The loop's (``guidectl console`` itself):

* :mod:`guidectl.console.bridge` -- the one adapter to :class:`~guidectl.loop.engine.GuideLoop`
  (commands in, decimated samples out; never waits, runs no thread);
* :mod:`guidectl.console.channel` -- the two pipes to the server (atomic, non-blocking
  writes: a full pipe drops a sample, never delays a cycle);
* :mod:`guidectl.console.rules` -- the one check of every operator request (both processes).

The web server's (:mod:`guidectl.console.process`, started and ended by the loop's):

* :mod:`guidectl.console.view` -- the loop as its messages show it;
* :mod:`guidectl.console.server` -- Starlette + uvicorn: the page, the JSON API, the
  server-sent-event stream, the session token;
* :mod:`guidectl.console.experiments` -- ``hil sweep`` / ``hil bench`` runs;
* :mod:`guidectl.console.plots` -- the Bokeh figures (BokehJS served from the bokeh wheel).
"""

from guidectl.console.bridge import ConsoleBridge
from guidectl.console.rules import BadValueError

__all__ = ["BadValueError", "ConsoleBridge"]
