"""The XLA CPU flag MJX needs is set by importing mjx_envs, before jax loads."""
import os
import subprocess
import sys

from mjx_envs import xla_flags


def test_importing_mjx_envs_sets_the_cpu_flag_before_jax():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    code = ("import mjx_envs, os, sys; import jax; jax.numpy.zeros(1).block_until_ready(); "
            "print(os.environ.get('XLA_FLAGS', ''))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    flags = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
    if xla_flags.jaxlib_knows_flag():
        assert "--xla_cpu_use_fusion_emitters=false" in flags
    else:  # jaxlib >= 0.11 aborts on the unknown flag
        assert "--xla_cpu_use_fusion_emitters" not in flags


def test_existing_flags_are_kept(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    xla_flags.ensure_cpu_flags()
    assert os.environ["XLA_FLAGS"].startswith("--xla_dump_to=/tmp/x")
