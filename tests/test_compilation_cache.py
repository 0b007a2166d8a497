"""The commands' persistent compilation cache: on in its default folder, never over a folder
already chosen, off on request, and a second run of a case loads what the first compiled."""

import os
import subprocess
import sys

import jax
import pytest

from cfddem_jax import compilation_cache


@pytest.fixture
def unset(monkeypatch, tmp_path):
    """No folder chosen (as in a fresh process without JAX_COMPILATION_CACHE_DIR), the default
    folder under ``tmp_path``; the suite's own settings are put back afterwards."""
    saved = {k: getattr(jax.config, k) for k in ("jax_compilation_cache_dir",
                                                 "jax_persistent_cache_min_compile_time_secs")}
    monkeypatch.setenv("CFDDEM_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("CFDDEM_COMPILATION_CACHE", raising=False)
    jax.config.update("jax_compilation_cache_dir", None)
    yield tmp_path / "cache" / "xla"
    for k, v in saved.items():
        jax.config.update(k, v)


def test_default_folder_is_beside_the_contact_kernels(unset):
    assert compilation_cache.enable() == str(unset) == jax.config.jax_compilation_cache_dir
    assert unset.is_dir() and jax.config.jax_persistent_cache_min_compile_time_secs == 0.0


def test_a_folder_already_chosen_is_kept(unset, tmp_path):
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
    assert compilation_cache.enable() == str(tmp_path / "mine") == jax.config.jax_compilation_cache_dir
    assert not unset.exists()


def test_off_on_request_and_where_the_folder_cannot_be_made(unset, monkeypatch):
    monkeypatch.setenv("CFDDEM_COMPILATION_CACHE", "0")
    assert compilation_cache.enable() is None and not unset.exists()
    monkeypatch.delenv("CFDDEM_COMPILATION_CACHE")
    monkeypatch.setenv("CFDDEM_CACHE", "/proc/cfddem-jax")
    assert compilation_cache.enable() is None and jax.config.jax_compilation_cache_dir is None


def test_second_run_of_a_case_loads_its_programs(tmp_path):
    environ = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    environ["CFDDEM_CACHE"] = str(tmp_path / "cache")
    folder = tmp_path / "cache" / "xla"
    for k in (1, 2):
        out = subprocess.run([sys.executable, "-m", "cfddem_jax.cli", "run", "single-sphere", "--quiet",
                              "--set", "time.t_end=0.002", "--out", str(tmp_path / f"r{k}.h5")],
                             env=environ, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        if k == 1:
            first = sorted(os.listdir(folder))
            assert first  # programs were written
    assert sorted(os.listdir(folder)) == first  # the second run compiled nothing new
