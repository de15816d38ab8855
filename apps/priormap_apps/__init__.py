"""Applications of priormap, above the services.

The CLI, the demo, the synthetic world, evaluation, the ablation, the probes, replay and the benchmarks.
Nothing below (kernel, vehicle SDK, services) imports this package; `pyproject.toml`'s import-linter
contracts check it.
"""
