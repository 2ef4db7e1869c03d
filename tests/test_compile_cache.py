"""The CLI's on-disk compilation cache: where it goes, how it is turned off."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from exdyn_jax.compile_cache import cache_dir, enable_compile_cache


def test_cache_folder_precedence(monkeypatch, tmp_path):
    monkeypatch.delenv("EXDYN_COMPILE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "exdyn-jax" / "xla"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "exdyn-jax" / "xla"
    monkeypatch.setenv("EXDYN_COMPILE_CACHE", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"
    for off in ("off", "0", "none", "", "OFF"):
        monkeypatch.setenv("EXDYN_COMPILE_CACHE", off)
        assert cache_dir() is None


def test_a_folder_already_configured_in_jax_is_kept(monkeypatch, tmp_path):
    # the test session configures one (conftest); the CLI must not move it
    configured = jax.config.jax_compilation_cache_dir
    assert configured
    monkeypatch.setenv("EXDYN_COMPILE_CACHE", str(tmp_path / "elsewhere"))
    assert enable_compile_cache() == Path(configured)
    assert jax.config.jax_compilation_cache_dir == configured
    assert not (tmp_path / "elsewhere").exists()


def _compile_in_fresh_process(env):
    code = ("import jax, jax.numpy as jnp\n"
            "from exdyn_jax.compile_cache import enable_compile_cache\n"
            "print(enable_compile_cache(min_compile_time_s=0.0))\n"
            "print(jax.jit(lambda x: jnp.sin(x) * jnp.cos(x) + 1.0)(0.3))\n")
    env = {k: v for k, v in env.items() if not k.startswith("JAX_COMPILATION_CACHE") and not k.startswith("JAX_PERSISTENT")}
    proc = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120,
                          env={**env, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.splitlines()[0]


@pytest.mark.slow
def test_compilations_land_in_the_chosen_folder_and_off_writes_nothing(tmp_path):
    folder = tmp_path / "cache"
    assert _compile_in_fresh_process({**os.environ, "EXDYN_COMPILE_CACHE": str(folder)}) == str(folder)
    assert any(folder.iterdir())
    home = tmp_path / "home"
    out = _compile_in_fresh_process({**os.environ, "EXDYN_COMPILE_CACHE": "off", "HOME": str(home)})
    assert out == "None"
    assert not home.exists()
