"""Serving a trained run over websockets: `pvi-pipeline serve` and its clients.

    wire.py     msgpack framing, numpy arrays as {"__ndarray__", "data", "dtype", "shape"} maps
    session.py  one client's closed loop (a `RunPolicy.session()`) and the checks of its requests
    server.py   `PolicyServer`: the run loaded once, one thread and one session per connection
    client.py   `PolicyClient` (request / reply) and `RemotePolicy` (an `EvalPolicy`)

The protocol is documented in docs/user_guide.md ("Serving a policy").
"""

# The token pvi-pipeline clients send when none is given, and `serve --token`'s default.
TOKEN_ENV = "PVI_SERVE_TOKEN"
