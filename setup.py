"""Build steps ``pyproject.toml`` cannot state: generated protocol code and discovered packages.

``build_py`` runs for wheels, sdists' builds and editable installs alike, so the generated
``recede.v1`` modules always match the ``.proto`` files they come from (they are git-ignored,
never committed). Packages are discovered under each folder of ``package-dir`` (in
``pyproject.toml``) at build time, so a new task folder ships without editing a list.
"""

import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
PROTO_ROOT = HERE / "proto"


def package_dirs(root: Path = HERE) -> dict[str, str]:
    """``[tool.setuptools] package-dir`` of ``root/pyproject.toml``: import name -> folder."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # Python 3.10: tomli, a build requirement there (pyproject.toml)
        import tomli as tomllib
    with open(root / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["setuptools"]["package-dir"]


def discover_packages(root: Path = HERE) -> list[str]:
    """Every import package under the folders ``package-dir`` maps, in the tree at ``root``.

    A folder is a package if it holds a Python or MJCF file (a task folder needs no
    ``__init__.py``); caches and hidden folders are skipped.
    """
    found = []
    for name, folder in package_dirs(root).items():
        base = root / folder
        for d in sorted([base, *(p for p in base.rglob("*") if p.is_dir())]):
            rel = d.relative_to(base).parts
            if any(part.startswith((".", "__")) for part in rel):
                continue
            if any(f.suffix in (".py", ".xml") for f in d.iterdir() if f.is_file()):
                found.append(".".join((name, *rel)))
    return found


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
        """Generates the protocol code, then builds as ``build_py`` does."""
        generate_protos()
        super().run()


setup(packages=discover_packages(), cmdclass={"build_py": BuildPyWithProtos})
