"""What the service runs and holds between requests, apart from the routes:

- `context`: `AppContext`, everything one app owns (built once by `create_app`);
- `sessions`: streaming sessions and their table; `jobs`: the job pool and table;
- `worker`: the inference thread that owns every streamer call (micro-batched);
- `connection`: one live WebSocket connection (reader, processor, backpressure, answers in order); `ws_codec`: the
  frame format (parsing, reply frames); `save_scheduler`: when a connection's session is saved;
- `middleware`: ASGI middleware (token auth, body limit, rate limit, WebSocket Origin, log redaction);
- `metrics`: the Prometheus metrics of one app.
"""
