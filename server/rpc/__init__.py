"""The gRPC adapter: ``recede.v1.AgentService`` over engine agents.

``service`` is the servicer (validate, convert, call the engine, map errors to status codes) and
``convert`` the server's message conversions. The server process that hosts it (ports, health,
reflection, the Zenoh adapter beside it) is :mod:`recede.server.tools.serve`.
"""
