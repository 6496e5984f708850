"""The live view: what the drone sees and what its planner decides, in a
browser, live (``nanonav fly --view``, ``nanonav demo --view``) and from a run
folder (``nanonav view RUN_DIR``).

- ``model``: the page's state as JSON, one builder for live and replay;
- ``live``: the hub the OCU feeds (store-latest calls, bounded buffers);
- ``replay``: a run folder indexed by time;
- ``record``: ``--record-frames``, the camera frames as bounded JPEG files;
- ``server``: the aiohttp server (HTTP and WebSocket) and the token;
- ``static/``: the page, plain JS and canvas.

Only ``server`` imports aiohttp.
"""
