"""Task suites: ``tclewm_rl.envs.tasks.<suite>`` modules each exposing ``TASKS: list[TaskSpec]``.

``base`` holds the framework (``TaskSpec``, layouts); ``spatial``, ``object``, ``goal``, ``long`` are
the benchmark suites and ``smoke`` the per-skill development tasks. The registry
(:mod:`tclewm_rl.envs.registry`) imports them on demand.
"""
