"""The ZeroMQ wire, sans-I/O where it can be: the protocol (``protocol``), the Python client
(``client``) and CURVE authentication (``auth``). The full specification is docs/protocol.md.
It imports nothing of stagehil but ``errors`` and ``config``: a client needs no numerics.
"""
