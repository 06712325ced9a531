"""recede's v1 wire protocol: the protobuf and gRPC code generated from ``agent.proto`` at build.

The generated modules (``agent_pb2``, ``agent_pb2_grpc``) are written here by ``setup.py``'s
``build_py`` step and are not committed.
"""
