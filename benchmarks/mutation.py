"""Mutation testing of the engine and adapter modules, with mutmut; the score per module.

Run from the repository root (after ``pip install -e ".[test,mutation]"``)::

    python benchmarks/mutation.py                      # every module, the whole tests/ folder
    python benchmarks/mutation.py norms spline         # some modules
    python benchmarks/mutation.py --tests focused      # each module against its own test files
    python benchmarks/mutation.py --list               # the modules and their focused tests

It writes ``benchmarks/results/mutation.json`` and a section of ``BENCHMARKS.md`` (between
markers, so the rest of the file stays). A run of some modules updates their entries and keeps
the other modules' entries from the JSON file of the last run. Not part of CI: a module takes
minutes to an hour; run it before a release. Target: at least 90 % of the mutants killed in
every module.

How it works. For each module, a staged copy of the repository goes to
``build/mutation/<module>/`` (ignored by git; the repository itself is never touched), with the
server package at ``src/recede/server/`` and the shared protocol code at ``src/recede/protocol/``
so that mutmut's path-derived module names are the import names (``recede.server.engine.norms``).
``recede`` is a namespace package, so with ``src/`` first on the path ``recede.server`` and
``recede.protocol`` are imported from the staged, mutated copy while ``recede.v1``,
``recede.client`` and ``recede.tasks`` still come from the editable install;
``PYTHONPATH`` carries this to the subprocesses the tests start (``recede serve``, ...).
mutmut (pinned in the ``mutation`` extra) rewrites every function of the module into a
trampoline that dispatches to one mutant at a time, records which tests call which function,
then runs, per mutant, only the selected tests that call the mutated function (fastest first,
stopping at the first failure), each in a process forked from a fork server that has imported
nothing but pytest and the test modules (gRPC and Zenoh are not fork-safe once running).
Code that the tests run only in a subprocess (a ``recede serve`` server's stream input, say)
is never called in the test process, so mutmut finds no test for it; such mutants run every
selected test instead (``--untested skip`` leaves them ``no tests``): the subprocesses import
the mutated copy and inherit the choice of mutant.

mutmut leaves decorated functions alone (``@property``, ``@lru_cache``, the service's ``@_rpc``
handlers); the staged copy of the module under test has such decorators rewritten to the
equivalent assignment after the definition (``f = deco(f)``), so those functions are mutated
too. Module-level code (constants, tables) is not mutated.

Per module, the results file has the mutant counts by status, the score, the time taken and
every surviving mutant: its id (``mutmut show <id>`` in the module's stage prints it again),
its location in ``server/`` and its diff. The score is (killed + timeout + crashed) / checked
mutants, a crash (the test process killed by a signal, e.g. a segfault in MuJoCo) being a
failure any test run shows; ``no tests`` mutants (no selected test calls the function) and
``suspicious`` ones (an unexpected exit code) count as not killed.
"""

from __future__ import annotations

import argparse
import difflib
import fnmatch
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "build" / "mutation"
RESULTS = ROOT / "benchmarks" / "results" / "mutation.json"
# Surviving mutants judged equivalent (no observable behaviour differs), each with the reason.
EQUIVALENTS = ROOT / "benchmarks" / "mutation-equivalents.toml"
BEGIN = "<!-- recede mutation: begin -->"
END = "<!-- recede mutation: end -->"
TARGET = 0.90
MUTMUT_PIN = "mutmut==3.8.1"

# The packages a stage holds mutable copies of: repository folder -> staged folder under src/.
PACKAGES = {"server": "recede/server", "proto/recede/protocol": "recede/protocol"}

# The modules (paths in the repository) and, for --tests focused, the test files exercising each.
MODULES: dict[str, tuple[str, tuple[str, ...]]] = {
    "norms": ("server/engine/norms.py", ("test_norms", "test_cost", "test_spec")),
    "cost": ("server/engine/cost.py",
             ("test_cost", "test_derivatives", "test_riccati", "test_gradient")),
    "spline": ("server/engine/spline.py", ("test_spline", "test_ilqg", "test_planners")),
    "rollout": ("server/engine/rollout.py", ("test_rollout", "test_derivatives", "test_planners")),
    "derivatives": ("server/engine/derivatives.py",
                    ("test_derivatives", "test_gradient", "test_ilqg")),
    "riccati": ("server/engine/riccati.py", ("test_riccati", "test_ilqg")),
    "planners.base": ("server/engine/planners/base.py",
                      ("test_planners", "test_planner_family", "test_planner_seam", "test_robust",
                       "test_policy", "test_agent", "test_gradient", "test_ilqg", "test_wire")),
    "planners.registry": ("server/engine/planners/__init__.py",
                          ("test_planner_seam", "test_planners", "test_service")),
    "planners.sampling": ("server/engine/planners/sampling.py",
                          ("test_planners", "test_planner_seam", "test_agent")),
    "planners.gradient": ("server/engine/planners/gradient.py", ("test_gradient", "test_planners")),
    "planners.ilqg": ("server/engine/planners/ilqg.py", ("test_ilqg", "test_planners")),
    "planners.ilqs": ("server/engine/planners/ilqs.py",
                      ("test_planner_family", "test_planners", "test_planner_seam")),
    "planners.cross_entropy": ("server/engine/planners/cross_entropy.py",
                               ("test_planner_family", "test_planners", "test_robust")),
    "planners.sample_gradient": ("server/engine/planners/sample_gradient.py",
                                 ("test_planner_family", "test_planners")),
    "planners.mppi": ("server/engine/planners/mppi.py",
                      ("test_planner_family", "test_planners", "test_robust")),
    "planners.robust": ("server/engine/planners/robust.py",
                        ("test_robust", "test_planner_family", "test_planners")),
    "planners.robust_sampling": ("server/engine/planners/robust_sampling.py",
                                 ("test_planner_family", "test_robust", "test_planners")),
    "agent": ("server/engine/agent.py",
              ("test_agent", "test_planners", "test_wire", "test_service")),
    "planning": ("server/engine/planning.py", ("test_agent", "test_planners", "test_service")),
    "background": ("server/engine/background.py", ("test_agent", "test_service")),
    "state": ("server/engine/state.py", ("test_agent", "test_service", "test_rollout")),
    "service": ("server/rpc/service.py", ("test_service", "test_client", "test_wire")),
    "wire": ("server/rpc/convert.py", ("test_wire", "test_service", "test_client")),
    # test_stream reaches the adapter only through server subprocesses, where a mutant is seen
    # only with --per-mutant all (slow: every Zenoh test per mutant); the adapter's own tests run
    # it in process.
    "stream": ("server/streaming/server.py", ("test_stream_adapter",)),
    "payloads": ("server/streaming/payloads.py", ("test_stream_adapter", "test_wire")),
    # What the client shares with the server (recede.protocol).
    "protocol.policy": ("proto/recede/protocol/policy.py",
                        ("test_policy", "test_spline", "test_ilqg", "test_planners")),
    "protocol.messages": ("proto/recede/protocol/messages.py",
                          ("test_wire", "test_policy", "test_service", "test_client")),
    "protocol.quat": ("proto/recede/protocol/quat.py", ("test_quat", "test_policy")),
}


def _package(module: str) -> tuple[str, str]:
    """``(repository folder, staged folder)`` of the package holding a module's file."""
    file = MODULES[module][0]
    for folder, staged in PACKAGES.items():
        if file.startswith(folder + "/"):
            return folder, staged
    raise KeyError(f"{file} is in none of {', '.join(PACKAGES)}")


def _staged_file(module: str) -> str:
    """The module's file in its stage, relative to the stage (``src/recede/...``)."""
    folder, staged = _package(module)
    return f"src/{staged}/{MODULES[module][0].removeprefix(folder + '/')}"

# Top-level entries of the repository that the staged copy leaves out.
_SKIP_TOP = {".git", ".venv", "venv", ".venv-wheel", "build", "dist", "server", "mutants",
             ".pytest_cache", ".coverage", "MUJOCO_LOG.TXT"}
_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", ".pytest_cache")

# mutmut's exit codes by status (mutmut.stats.status_by_exit_code, 3.8.1).
_STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", 34: "skipped",
           35: "suspicious", 36: "timeout", 37: "caught by type check", -24: "timeout",
           24: "timeout", 152: "timeout", 255: "timeout", -11: "segfault", -9: "segfault",
           2: "interrupted", None: "not checked"}


def status_of(exit_code: int | None) -> str:
    """The status mutmut gives a mutant's exit code (``suspicious`` for unknown codes)."""
    return _STATUS.get(exit_code, "suspicious")


# --- staging -------------------------------------------------------------------------------------

def desugar_decorators(source: str) -> str:
    """Rewrites decorated functions as a definition plus an assignment, so mutmut mutates them.

    ``@a`` ``@b(x)`` ``def f`` becomes ``def f`` then ``f = a(b(x)(f))``: the same object bound to
    the same name. ``@staticmethod`` and ``@classmethod`` alone (which mutmut handles) and
    property setters (``@name.setter``, which need the property under the same name) stay.

    Args:
        source: a module's source.

    Returns:
        The rewritten source.
    """
    import libcst as cst

    class Desugar(cst.CSTTransformer):
        def leave_FunctionDef(self, original, updated):
            decorators = list(updated.decorators)
            if not decorators:
                return updated
            names = [cst.Module([]).code_for_node(d.decorator) for d in decorators]
            if names in (["staticmethod"], ["classmethod"]) or any(
                    re.search(r"\.(setter|getter|deleter)$", n) for n in names):
                return updated
            if any(n in ("staticmethod", "classmethod") for n in names):
                return updated
            name = updated.name.value
            expr = name
            for n in reversed(names):
                expr = f"{n}({expr})"
            leading = decorators[0].leading_lines
            bare = updated.with_changes(decorators=[], leading_lines=[*leading,
                                                                      *updated.leading_lines])
            return cst.FlattenSentinel([bare, cst.parse_statement(f"{name} = {expr}\n")])

    return cst.parse_module(source).visit(Desugar()).code


def tests_for(module: str, tests: str) -> list[str]:
    """The pytest arguments that select a module's tests.

    Args:
        module: a key of :data:`MODULES`.
        tests: ``all`` (the whole ``tests/`` folder) or ``focused`` (the module's test files).
    """
    if tests == "all":
        return ["tests/"]
    files = [f"tests/{name}.py" for name in MODULES[module][1]]
    return [f for f in files if (ROOT / f).is_file()] or ["tests/"]


def stage(module: str, selection: list[str], pytest_args: list[str], keep: bool,
          warmup: str = "collect") -> Path:
    """Writes the staged copy of the repository for one module; returns its folder.

    Args:
        module: a key of :data:`MODULES`.
        selection: pytest arguments selecting the tests (paths relative to the root).
        pytest_args: extra pytest arguments for every test run.
        keep: reuse an earlier stage's mutmut results (only changed functions are retested).
        warmup: what mutmut's fork server loads before forking a process per mutant:
            ``collect`` (pytest collects the tests once: fast) or ``none`` (every mutant's
            process imports the tests itself: slower, but no state made at import or
            collection time is shared by the mutants).
    """
    path = STAGE / module
    if path.exists() and not keep:
        shutil.rmtree(path)
    fresh = not (path / "mutants").exists()
    path.mkdir(parents=True, exist_ok=True)
    also_copy = []
    for entry in sorted(ROOT.iterdir()):
        if entry.name in _SKIP_TOP or entry.name == "pyproject.toml" or \
                entry.name.endswith(".egg-info"):
            continue
        target = path / entry.name
        if target.is_dir():
            shutil.rmtree(target)
        if entry.is_dir():
            shutil.copytree(entry, target, ignore=_IGNORE, symlinks=True)
        else:
            shutil.copy2(entry, target)
        if entry.name not in ("tests",):
            also_copy.append(entry.name + ("/" if entry.is_dir() else ""))
    source_file = path / _staged_file(module)
    for folder, staged in PACKAGES.items():
        source = path / "src" / staged
        if fresh:
            # With --keep the earlier copy stays, so mutmut sees which functions changed.
            if source.exists():
                shutil.rmtree(source)
            shutil.copytree(ROOT / folder, source, ignore=_IGNORE)
            continue
        for file in (ROOT / folder).rglob("*.py"):
            target = source / file.relative_to(ROOT / folder)
            text = file.read_text()
            if target != source_file and (not target.exists() or target.read_text() != text):
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(text)
    # The module as mutated, for the survivors' line numbers (the repository may change
    # meanwhile), and its decorators desugared in the stage.
    original = (ROOT / MODULES[module][0]).read_text()
    (path / "original.py").write_text(original)
    source_file.write_text(desugar_decorators(original))
    # mutmut's source folder must exist before Python first looks at it (PYTHONPATH).
    (path / "mutants" / "src").mkdir(parents=True, exist_ok=True)
    rel_file = _staged_file(module)
    config = {
        "source_paths": [f"src/{staged}" for staged in PACKAGES.values()],
        "only_mutate": [rel_file],
        "pytest_add_cli_args_test_selection": selection,
        "pytest_add_cli_args": ["-p", "no:cacheprovider", *pytest_args],
        "also_copy": also_copy,
        "process_isolation": "forkserver",
        "forkserver_warmup": warmup,
        "use_git_change_detection": False,
        "use_setproctitle": False,
    }
    text = (ROOT / "pyproject.toml").read_text()
    text = text.split("\n[tool.mutmut]", 1)[0].rstrip("\n") + "\n\n[tool.mutmut]\n"
    text += "".join(f"{key} = {json.dumps(value)}\n" for key, value in config.items())
    (path / "pyproject.toml").write_text(text)
    return path


# --- running mutmut ------------------------------------------------------------------------------

def _mutmut_driver(argv: list[str]) -> int:
    """Runs the mutmut command line in this process, with the tests of each mutant fastest first.

    mutmut's fork server hands a mutant's tests to pytest in set order; sorting them by the
    durations from the stats run makes a killed mutant fail in its fastest test. Unless
    ``RECEDE_MUTATION_UNTESTED=skip``, mutants of functions that no test calls in the test
    process run every selected test instead of being marked ``no tests``. Nothing from
    ``recede`` may be imported here: the fork server must import the staged, mutated copy.
    """
    from mutmut.__main__ import cli
    from mutmut.state import state
    from mutmut.workers.isolation import ForkServerRunner

    submit = ForkServerRunner.submit

    def sorted_submit(self, mutant_name, tests, cpu_time_limit, estimated_time):
        durations = state().duration_by_test
        tests = sorted(tests, key=lambda t: (durations.get(t, 0.0), t))
        return submit(self, mutant_name, tests, cpu_time_limit, estimated_time)

    ForkServerRunner.submit = sorted_submit

    every_test = os.environ.get("RECEDE_MUTATION_PER_MUTANT", "callers") == "all"
    if every_test or os.environ.get("RECEDE_MUTATION_UNTESTED", "all-tests") == "all-tests":
        import mutmut.__main__ as mutmut_main
        from mutmut.mutation.data import SourceFileMutationData
        from mutmut.utils.file_utils import walk_mutatable_files
        from mutmut.utils.format_utils import mangled_name_from_mutant_name

        collect_or_load_stats = mutmut_main.collect_or_load_stats

        def with_untested_on_all(runner, **kwargs):
            # Functions that no test calls in the test process (code the tests run only in a
            # subprocess, e.g. a `recede serve` server's stream input) get every selected
            # test: the subprocesses import the mutated copy with the mutant chosen.
            collect_or_load_stats(runner, **kwargs)
            tests = state().tests_by_mangled_function_name
            every = set(state().duration_by_test)
            for path in walk_mutatable_files():
                data = SourceFileMutationData(path=path)
                data.load()
                for key in data.exit_code_by_key:
                    name = mangled_name_from_mutant_name(key)
                    if every_test or not tests.get(name):
                        tests[name] = set(every)

        mutmut_main.collect_or_load_stats = with_untested_on_all
    try:
        cli(argv, prog_name="mutmut")
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 1
    return 0


def _meta_path(path: Path, module: str) -> Path:
    return path / "mutants" / (_staged_file(module) + ".meta")


def _counts(path: Path, module: str) -> dict[str, int]:
    try:
        codes = json.loads(_meta_path(path, module).read_text())["exit_code_by_key"]
    except (OSError, ValueError, KeyError):
        return {}
    counts: dict[str, int] = {}
    for code in codes.values():
        counts[status_of(code)] = counts.get(status_of(code), 0) + 1
    return counts


def run_mutmut(path: Path, module: str, max_children: int, untested: str = "all-tests",
               mutants: list[str] | None = None, per_mutant: str = "callers",
               poll: float = 20.0) -> tuple[int, float]:
    """Runs ``mutmut run`` in a module's stage, printing progress; returns (exit code, seconds).

    mutmut's own output goes to ``mutmut.log`` in the stage.

    Args:
        path: the stage.
        module: a key of :data:`MODULES`.
        max_children: mutants tested in parallel.
        untested: ``all-tests`` (mutants of functions no test calls in the test process run
            every selected test) or ``skip`` (mutmut marks them ``no tests``).
        mutants: only (re)test these mutant ids or shell patterns of them (default: every
            mutant without a result yet).
        per_mutant: ``callers`` (a mutant runs the selected tests that call its function in the
            test process) or ``all`` (every selected test: for code the tests reach mostly
            through servers in subprocesses, such as the stream and service modules).
        poll: seconds between progress lines.
    """
    env = dict(os.environ)
    env["RECEDE_MUTATION_UNTESTED"] = untested
    env["RECEDE_MUTATION_PER_MUTANT"] = per_mutant
    env["PYTHONPATH"] = os.pathsep.join(
        [str(path / "mutants" / "src")] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                           if p])
    env.pop("MUTANT_UNDER_TEST", None)
    command = [sys.executable, str(Path(__file__).resolve()), "--mutmut-driver", "run",
               "--max-children", str(max_children), *(mutants or [])]
    start = time.monotonic()
    with open(path / "mutmut.log", "w") as log:
        proc = subprocess.Popen(command, cwd=path, env=env, stdout=log, stderr=subprocess.STDOUT)
        last = None
        try:
            while proc.poll() is None:
                try:
                    proc.wait(timeout=poll)
                except subprocess.TimeoutExpired:
                    pass
                counts = _counts(path, module)
                total = sum(counts.values())
                done = total - counts.get("not checked", 0)
                line = (f"  {module}: {done}/{total} mutants checked"
                        + "".join(f", {v} {k}" for k, v in sorted(counts.items())
                                  if k != "not checked")) if total else \
                    f"  {module}: generating mutants and collecting test stats"
                if line != last:
                    elapsed = time.monotonic() - start
                    print(f"{line} ({elapsed / 60:.1f} min)", file=sys.stderr, flush=True)
                    last = line
        except KeyboardInterrupt:
            proc.terminate()
            proc.wait()
            raise
    return proc.returncode, time.monotonic() - start


# --- results -------------------------------------------------------------------------------------

def _original(module: str) -> Path:
    """The module's source as its stage mutated it (else as it is now in the repository)."""
    staged = STAGE / module / "original.py"
    return staged if staged.is_file() else ROOT / MODULES[module][0]


def _function_span(module: str, key: str) -> tuple[int, int, int] | None:
    """The function a mutant id names in ``server/``: (``def`` line, last line, first line).

    The first line is that of its first decorator, or the ``def`` line.
    """
    import ast

    mangled = key.rpartition(".")[2].partition("__mutmut_")[0]
    if mangled.startswith("x_"):
        cls, name = None, mangled[2:]
    else:  # xǁClassǁmethod
        _, cls, name = mangled.split("ǁ")
    tree = ast.parse(_original(module).read_text())
    functions = (ast.FunctionDef, ast.AsyncFunctionDef)

    def span(node):
        first = min([node.lineno] + [d.lineno for d in node.decorator_list])
        return node.lineno, node.end_lineno, first

    for node in ast.walk(tree):
        if cls is not None and isinstance(node, ast.ClassDef) and node.name == cls:
            for item in node.body:
                if isinstance(item, functions) and item.name == name:
                    return span(item)
        if cls is None and isinstance(node, functions) and node.name == name:
            return span(node)
    return None


def _diff_line(diff: str) -> int | None:
    """The line, counted in the diffed function's text, of a diff's first change."""
    number = None
    for line in diff.splitlines():
        hunk = re.match(r"@@ -(\d+)", line)
        if hunk:
            number = int(hunk.group(1))
        elif number is None or line.startswith(("---", "+++")):
            continue
        elif line.startswith(("-", "+")):
            return number
        else:
            number += 1
    return None


def _location(module: str, key: str, diff: str) -> tuple[str, str]:
    """Where in ``server/`` a mutant's diff applies, and the change in one line."""
    diff_lines = diff.splitlines()
    removed = [ln[1:] for ln in diff_lines if ln.startswith("-") and not ln.startswith("---")]
    added = [ln[1:] for ln in diff_lines if ln.startswith("+") and not ln.startswith("+++")]
    rel = MODULES[module][0]
    lines = _original(module).read_text().splitlines()
    span = _function_span(module, key)
    number = None
    if span is not None:
        where = f"{rel}:{span[0]}"
        # The diffed text starts with the comments right above the function (libcst's leading
        # lines), then its ``def`` (the stage has no decorators): map its lines to the file's.
        above = span[2] - 1
        while above >= 1 and (not lines[above - 1].strip() or
                              lines[above - 1].lstrip().startswith("#")):
            above -= 1
        comments = [ln for ln in lines[above:span[2] - 1]]
        while comments and not comments[0].strip():
            comments.pop(0)
        offset = _diff_line(diff)
        if offset is not None:
            number = span[0] + offset - (len(comments) + 1)
        if removed and not (number and 1 <= number <= len(lines)
                            and lines[number - 1].strip() == removed[0].strip()):
            number = next((n for n in range(span[0], min(span[1], len(lines)) + 1)
                           if lines[n - 1].strip() == removed[0].strip()), number)
    else:
        where = rel
    if number:
        where = f"{rel}:{number}"
    if len(removed) == 1 and len(added) == 1:
        change = compact_change(removed[0].strip(), added[0].strip())
    else:
        change = (" / ".join(x.strip() for x in removed) + " -> "
                  + " / ".join(x.strip() for x in added))
    return where, change


def compact_change(removed: str, added: str) -> str:
    """The changed tokens of a one-line mutation (``a + b`` to ``a - b`` gives ``+`` -> ``-``).

    Args:
        removed: the original line.
        added: the mutated line.
    """
    a = re.findall(r"\w+|\s+|.", removed)
    b = re.findall(r"\w+|\s+|.", added)
    parts = []
    for op, i1, i2, j1, j2 in difflib.SequenceMatcher(a=a, b=b, autojunk=False).get_opcodes():
        if op == "equal":
            continue
        before, after = "".join(a[i1:i2]).strip(), "".join(b[j1:j2]).strip()
        if op == "delete":
            parts.append(f"drops `{before}`")
        elif op == "insert":
            context = "".join(a[max(0, i1 - 2):i1]).strip()
            parts.append(f"`{after}` added after `{context}`" if context else f"adds `{after}`")
        else:
            parts.append(f"`{before}` -> `{after}`")
    return "; ".join(parts) if parts else "(no textual change)"


def changed_lines(diff: str) -> tuple[str, str]:
    """A mutant's original and mutated lines (stripped, `` / ``-joined) from its diff."""
    body = diff.splitlines()
    removed = [x[1:].strip() for x in body if x.startswith("-") and not x.startswith("---")]
    added = [x[1:].strip() for x in body if x.startswith("+") and not x.startswith("+++")]
    return " / ".join(removed), " / ".join(added)


def load_equivalents(path: Path = EQUIVALENTS) -> dict[tuple[str, str, str], str]:
    """The judged-equivalent mutants: ``(module, original, mutant)`` lines to the reason.

    Keyed by the code, not by mutmut's ids, which renumber when a function changes: an entry
    keeps applying while the line it names is unchanged.
    """
    if not path.is_file():
        return {}
    import tomllib

    entries = tomllib.loads(path.read_text()).get("equivalent", [])
    return {(e["module"], e["original"], e["mutant"]): e["reason"] for e in entries}


def mark_equivalents(name: str, entry: dict, equivalents: dict) -> dict:
    """Annotates a module's survivors with their equivalence reasons and scores without them."""
    count = 0
    for s in entry["survivors"]:
        reason = None
        if s["status"] == "survived":
            reason = equivalents.get((name, *changed_lines(s["diff"])))
        s["equivalent"] = reason
        count += reason is not None
    entry["equivalent"] = count
    checked = entry["mutants"] - entry.get("not_checked", 0)
    killed = entry["killed"] + entry["timeout"] + entry.get("crashed", 0)
    entry["score_without_equivalents"] = (killed / (checked - count) if checked > count
                                          else None)
    return entry


def collect(path: Path, module: str, seconds: float, selection: list[str],
            pytest_args: list[str]) -> dict:
    """One module's entry of the results file, read from its stage."""
    from mutmut.mutation.diff_apply import get_diff_for_mutant

    meta = json.loads(_meta_path(path, module).read_text())
    codes = meta["exit_code_by_key"]
    counts = {s: 0 for s in ("killed", "survived", "timeout", "no tests", "suspicious",
                             "segfault", "skipped", "not checked")}
    for code in codes.values():
        counts[status_of(code)] = counts.get(status_of(code), 0) + 1
    rel = _staged_file(module)
    survivors = []
    cwd = os.getcwd()
    os.chdir(path)
    try:
        for key, code in sorted(codes.items(), key=lambda kv: _natural(kv[0])):
            status = status_of(code)
            if status in ("killed", "timeout", "segfault", "skipped", "caught by type check"):
                continue
            try:
                diff = get_diff_for_mutant(key, path=rel)
            except Exception as e:  # noqa: BLE001 - a missing diff must not lose the run
                diff = f"(no diff: {e})"
            where, change = _location(module, key, diff)
            survivors.append({"id": key, "status": status, "location": where, "change": change,
                              "diff": diff})
    finally:
        os.chdir(cwd)
    survivors.sort(key=lambda x: int(x["location"].rpartition(":")[2] or 0)
                   if x["location"].rpartition(":")[2].isdigit() else 0)
    checked = len(codes) - counts["not checked"] - counts["skipped"]
    killed = counts["killed"] + counts["timeout"] + counts["segfault"]
    return {
        "module": MODULES[module][0],
        "mutants": len(codes),
        "killed": counts["killed"],
        "survived": counts["survived"],
        "timeout": counts["timeout"],
        "no_tests": counts["no tests"],
        "crashed": counts["segfault"],
        "suspicious": counts["suspicious"],
        "not_checked": counts["not checked"],
        "score": killed / checked if checked else None,
        "complete": counts["not checked"] == 0,
        "wall_s": seconds,
        "mutants_per_min": 60.0 * checked / seconds if seconds > 0 else None,
        "tests": selection,
        "pytest_args": pytest_args,
        "survivors": survivors,
    }


def _natural(key: str) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", key)]


def markdown(results: dict) -> list[str]:
    """The BENCHMARKS.md section of the results (every module in the results file)."""
    m = results["machine"]
    lines = [
        BEGIN,
        "## Mutation testing (`python benchmarks/mutation.py`)",
        "",
        (f"Machine: {m['cpu']}, {m['cpus']} CPUs; Python {m['python']}; {MUTMUT_PIN}. Each "
         "module is mutated on its own (function bodies, decorated functions included) and each "
         "mutant runs the selected tests that call the mutated function. Score: (killed + "
         "timeout + crashed) / checked mutants. Equivalent: survivors judged to change no "
         "observable behaviour (`benchmarks/mutation-equivalents.toml`, each with its reason, "
         f"listed below). Target: >= {100 * TARGET:.0f} % per module, counting the "
         "equivalent mutants out. Every survivor's diff is in "
         "`benchmarks/results/mutation.json`. A decorator's own body (`service._rpc`) runs at "
         "import, before mutmut activates a mutant, so its mutants survive whatever the tests "
         "do; the status mapping it applies lives in `service._call`, whose mutants count."),
        "",
        ("| module | mutants | killed | timeout | crashed | survived | equivalent | no tests "
         "| score | without equivalents | target | tests | run on | minutes | mutants/min |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def pct(x):
        return "-" if x is None else f"{100 * x:.1f} %"

    for name in MODULES:
        r = results["modules"].get(name)
        if r is None:
            continue
        adjusted = r.get("score_without_equivalents")
        met = "-" if adjusted is None else ("yes" if adjusted >= TARGET else "**no**")
        if not r["complete"]:
            met += f" (incomplete: {r['not_checked']} not checked)"
        tests = "all" if r["tests"] == ["tests/"] else ", ".join(
            Path(t).stem for t in r["tests"])
        lines.append(
            f"| {r['module']} | {r['mutants']} | {r['killed']} | {r['timeout']} "
            f"| {r.get('crashed', 0)} | {r['survived']} | {r.get('equivalent', 0)} "
            f"| {r['no_tests']} | {pct(r['score'])} | {pct(adjusted)} | {met} | {tests} "
            f"| {r['date']} | {r['wall_s'] / 60:.1f} | {r['mutants_per_min'] or 0:.1f} |")

    def item(s, reason=None):
        status = "" if s["status"] == "survived" else f" ({s['status']})"
        text = f"  - `{s['location'].split('/', 1)[1]}`{status}: {s['change']}"
        return (text + (f" - {reason}" if reason else "")).replace("|", "\\|")

    lines += ["", "Surviving mutants not judged equivalent (location: change):", ""]
    for name in MODULES:
        r = results["modules"].get(name)
        rest = [s for s in (r or {}).get("survivors", []) if not s.get("equivalent")]
        if not rest:
            continue
        lines.append(f"- {r['module']}:")
        lines += [item(s) for s in rest[:30]]
        if len(rest) > 30:
            lines.append(f"  - ... and {len(rest) - 30} more in the JSON file")
    total = sum(r.get("equivalent", 0) for r in results["modules"].values())
    lines += ["", f"<details><summary>Equivalent mutants ({total}), one line each on why"
                  "</summary>", ""]
    for name in MODULES:
        r = results["modules"].get(name)
        same = [s for s in (r or {}).get("survivors", []) if s.get("equivalent")]
        if same:
            lines.append(f"- {r['module']}:")
            lines += [item(s, s["equivalent"]) for s in same]
    lines += ["", "</details>", "", END]
    return lines


def write_section(path: Path, lines: list[str]) -> None:
    """Replaces (or appends) the mutation section of a markdown file (the benches' helper)."""
    from recede.server.tools.report import write_section as write

    write(path, lines, begin=BEGIN, end=END)


# --- command line --------------------------------------------------------------------------------

def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (see ``python benchmarks/mutation.py --help``)."""
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Modules: " + ", ".join(MODULES) + ". Stages go to build/mutation/<module>/; "
               "there, `mutmut show <id>` prints a mutant, `mutmut browse` browses them and "
               "`PYTHONPATH=$PWD/mutants/src mutmut run <id>` tests one again.")
    parser.add_argument("modules", nargs="*", metavar="MODULE",
                        help="modules to mutate (default: all); shell patterns like 'planners.*'")
    parser.add_argument("--tests", choices=("all", "focused"), default="all",
                        help="test selection: the whole tests/ folder (default) or the module's "
                             "own test files (faster; see --list)")
    parser.add_argument("--pytest-args", default="",
                        help="extra pytest arguments for every run, e.g. \"-m 'not slow'\"")
    parser.add_argument("--max-children", type=int, default=os.cpu_count() or 1,
                        help="mutants tested in parallel (default: the CPU count)")
    parser.add_argument("--warmup", choices=("collect", "none"), default="collect",
                        help="collect: the fork server collects the tests once (default, fast); "
                             "none: each mutant's process imports them itself (slower; shares "
                             "no import-time state such as caches between mutants)")
    parser.add_argument("--untested", choices=("all-tests", "skip"), default="all-tests",
                        help="mutants of functions that no test calls in the test process (code "
                             "run only in the servers the tests start): run every selected test "
                             "(default) or skip them as 'no tests'")
    parser.add_argument("--per-mutant", choices=("callers", "all"), default="callers",
                        help="tests per mutant: the selected tests that call the mutated function "
                             "in the test process (default), or all selected tests (slower; for "
                             "stream and service, which the tests reach through server "
                             "subprocesses)")
    parser.add_argument("--mutants", nargs="+", metavar="ID",
                        help="only (re)test these mutant ids or patterns "
                             "('recede.server.streaming.server.xǁAgentStreamsǁ_on_input*'); "
                             "with --keep the other results stay")
    parser.add_argument("--keep", action="store_true",
                        help="reuse the stage of the last run: only mutants of changed "
                             "functions are tested again (default: a fresh stage)")
    parser.add_argument("--no-run", action="store_true",
                        help="only read the results of the modules' last stages again (e.g. "
                             "after a mutmut run by hand there) and rewrite the reports")
    parser.add_argument("--json", default=str(RESULTS), help="results file")
    parser.add_argument("--output", default=str(ROOT / "BENCHMARKS.md"), help="markdown report")
    parser.add_argument("--list", action="store_true", help="list the modules and exit")
    parser.add_argument("--mutmut-driver", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Stages, mutates and scores each selected module; writes the JSON file and the section."""
    args = parse_args(argv)
    if args.mutmut_driver is not None:
        return _mutmut_driver(args.mutmut_driver)
    if args.list:
        for name, (file, tests) in MODULES.items():
            print(f"{name:<18} {file:<36} focused tests: {', '.join(tests)}")
        return 0
    names = []
    for pattern in args.modules or list(MODULES):
        matched = [n for n in MODULES if fnmatch.fnmatch(n, pattern)
                   or MODULES[n][0] in (pattern, f"server/{pattern}")]
        if not matched:
            print(f"mutation: unknown module {pattern!r}; modules: {', '.join(MODULES)}",
                  file=sys.stderr)
            return 2
        names += [n for n in matched if n not in names]
    try:
        import mutmut
    except ImportError:
        print(f'mutation: needs {MUTMUT_PIN}: pip install -e ".[mutation]"', file=sys.stderr)
        return 2
    if getattr(mutmut, "__version__", MUTMUT_PIN.split("==")[1]) != MUTMUT_PIN.split("==")[1]:
        print(f"mutation: warning: tested with {MUTMUT_PIN}, found {mutmut.__version__}",
              file=sys.stderr)

    from recede.server.tools.bench import machine

    equivalents = load_equivalents()
    pytest_args = shlex.split(args.pytest_args)
    json_path = Path(args.json)
    results = {"modules": {}}
    if json_path.is_file():
        results["modules"] = json.loads(json_path.read_text()).get("modules", {})
    status = 0
    for index, name in enumerate(names, 1):
        selection = tests_for(name, args.tests)
        if args.no_run:
            path, earlier = STAGE / name, results["modules"].get(name, {})
            code, seconds = earlier.get("mutmut_exit", 0), earlier.get("wall_s", 0.0)
            selection = earlier.get("tests", selection)
            pytest_args = earlier.get("pytest_args", pytest_args)
            print(f"[{index}/{len(names)}] {name}: reading build/mutation/{name}",
                  file=sys.stderr, flush=True)
        else:
            print(f"[{index}/{len(names)}] {name}: staging build/mutation/{name} (tests: "
                  f"{' '.join(selection)})", file=sys.stderr, flush=True)
            path = stage(name, selection, pytest_args, args.keep, args.warmup)
            code, seconds = run_mutmut(path, name, args.max_children, args.untested,
                                       args.mutants, args.per_mutant)
        if not _meta_path(path, name).exists():
            print(f"  {name}: mutmut failed (exit {code}); see {path / 'mutmut.log'}",
                  file=sys.stderr)
            status = 1
            continue
        entry = collect(path, name, seconds, selection, pytest_args)
        if args.mutants and not args.no_run:
            # A partial rerun: the rate is that of the mutants it ran; the time adds up.
            keys = json.loads(_meta_path(path, name).read_text())["exit_code_by_key"]
            ran = [k for k in keys if any(fnmatch.fnmatch(k, m) or k == m for m in args.mutants)]
            entry["mutants_per_min"] = 60.0 * len(ran) / seconds if seconds > 0 else None
            if args.keep and name in results["modules"]:
                entry["wall_s"] = seconds + results["modules"][name].get("wall_s", 0.0)
        entry["date"] = time.strftime("%Y-%m-%d")
        entry["mutmut_exit"] = code
        entry["per_mutant"] = (results["modules"].get(name, {}).get("per_mutant", "callers")
                               if args.no_run else args.per_mutant)
        entry["untested"] = (results["modules"].get(name, {}).get("untested", "skip")
                             if args.no_run else args.untested)
        entry["warmup"] = (results["modules"].get(name, {}).get("warmup", "collect")
                           if args.no_run else args.warmup)
        results["modules"][name] = entry
        score = "-" if entry["score"] is None else f"{100 * entry['score']:.1f} %"
        print(f"  {name}: score {score} ({entry['killed']} killed, {entry['timeout']} timeout, "
              f"{entry['survived']} survived, {entry['no_tests']} no tests of "
              f"{entry['mutants']}) in {seconds / 60:.1f} min, "
              f"{entry['mutants_per_min'] or 0:.1f} mutants/min", file=sys.stderr, flush=True)
        if code != 0:
            print(f"  {name}: mutmut exited {code}; see {path / 'mutmut.log'}", file=sys.stderr)
            status = 1
        # Written after every module, so an interrupted run keeps what it finished.
        results["machine"] = machine()
        results["mutmut"] = MUTMUT_PIN
        results["target"] = TARGET
        results["modules"] = {n: mark_equivalents(n, results["modules"][n], equivalents)
                              for n in MODULES if n in results["modules"]}
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(results, indent=2) + "\n")
        write_section(Path(args.output), markdown(results))
    if "machine" in results:
        print(f"wrote {args.json} and {args.output}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
