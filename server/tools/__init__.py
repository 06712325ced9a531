"""The ``recede`` command and what it runs: the demo, the task benchmark and the task checks."""
