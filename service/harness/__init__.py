"""Compositions of the daemon with the emulated arm: the lockstep harness, the experiment runner and
parameter sweeps. With `service.cli` the only part of `service` that may import `virtual_bus`
(tests/test_architecture.py): library code that the CLI and the tests both call.
"""
