"""Generates the gRPC code from ``proto/`` whenever the package is built.

Everything else is configured in ``pyproject.toml``. ``build_py`` runs for wheels, sdists' builds
and editable installs alike, so the generated ``recede.v1`` modules always match the ``.proto``
files they come from (they are git-ignored, never committed).
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

PROTO_ROOT = Path(__file__).resolve().parent / "proto"


def generate_protos() -> None:
    """Runs protoc (from grpcio-tools) on every ``proto/recede/v1/*.proto``."""
    from importlib import resources

    from grpc_tools import protoc

    well_known = str(resources.files("grpc_tools") / "_proto")
    for proto in sorted(PROTO_ROOT.glob("recede/v1/*.proto")):
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{well_known}",
            f"--python_out={PROTO_ROOT}",
            f"--pyi_out={PROTO_ROOT}",
            f"--grpc_python_out={PROTO_ROOT}",
            str(proto.relative_to(PROTO_ROOT)),
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {proto}")


class BuildPyWithProtos(build_py):
    """``build_py`` that generates the protocol code first."""

    def run(self) -> None:
        generate_protos()
        super().run()


setup(cmdclass={"build_py": BuildPyWithProtos})
