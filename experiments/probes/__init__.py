"""Probes: one-off physics and rendering checks behind findings in docs/ (not benchmarks).

`insertion_probe` (where a pushed peg stops), `physics_sweep` (solver settings vs
insertion and speed), `render_check` (our frames vs MuJoCo's renderer); each is
`python -m experiments.probes.NAME --help`.
"""
