"""The ZeroMQ wire, sans-I/O where it can be: error codes (``errors``), states (``states``),
commands (``commands``), replies (``replies``), telemetry framing (``telemetry``), the Python
client (``client``) and CURVE authentication (``auth``). The full specification is
docs/protocol.md. It imports nothing of stagehil but ``errors``: a client needs no numerics.
"""
