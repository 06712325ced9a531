"""The exit codes of every ``recede`` command: one table.

``recede --help`` prints :data:`EXIT_CODES`; the README lists the same.
"""

from __future__ import annotations

EXIT_FAILED = 1       # a task failed: its success criterion, a conformance check, not SERVING
EXIT_USAGE = 2        # the command cannot run as asked: bad options or input, unreachable server
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT), as shells report it
EXIT_CODES = f"""exit codes:
  0    done: a demo, bench or check that passed; serve and watch stopped by Ctrl-C or
       SIGTERM (their normal end)
  {EXIT_FAILED}    a task failed: its success criterion (demo, bench), a conformance check
       (tasks --check), or not SERVING (health)
  {EXIT_USAGE}    usage error: bad options or input (unknown task, malformed endpoint, port
       in use), or a server that cannot be reached
  {EXIT_INTERRUPTED}  interrupted (Ctrl-C) before a demo, bench or check finished
"""
