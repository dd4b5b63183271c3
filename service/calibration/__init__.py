"""Identify a module's torsion zero and friction (eq 19) from motions under closed-loop control."""
