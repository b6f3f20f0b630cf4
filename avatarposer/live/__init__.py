"""Live streaming for headsets: protocol v1 over websockets, a VMC sender and a real-time log client.

* :mod:`.protocol` -- the messages: pure parsing, validation and encoding.
* :mod:`.server` -- :class:`LiveServer` (asyncio, ``websockets``), one stream per connection.
* :mod:`.vmc` -- :class:`VmcSender`: every pose as VMC protocol OSC bundles (Unity HumanBodyBones).
* :mod:`.replay` -- :func:`replay_log`: a tracker log paced through a server in real time, measured.

``docs/live.md`` documents the protocol and the commands (``avatarposer live serve|replay``).
"""
from .protocol import PROTOCOL_VERSION, ProtocolError, parse_message
from .replay import ReplayReport, replay_log
from .server import BackgroundServer, LiveServer, RemoteHostError
from .vmc import VmcSender

__all__ = ["PROTOCOL_VERSION", "ProtocolError", "parse_message", "LiveServer", "BackgroundServer", "RemoteHostError",
           "VmcSender", "ReplayReport", "replay_log"]
