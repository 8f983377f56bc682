"""The persistent JAX compilation cache: on by default, the user's folder kept, an opt-out."""

from __future__ import annotations

import jax

from asal_batch import compile_cache as CC


def test_default_folder_follows_xdg_cache_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert CC.default_cache_dir() == tmp_path / "asal_batch" / "jax"


def test_the_opt_out_leaves_the_cache_off(monkeypatch):
    monkeypatch.setenv(CC.DISABLE_ENV, "1")
    assert CC.enable_compile_cache() is None


def test_a_folder_the_user_set_is_kept():
    # tests/conftest.py sets JAX_COMPILATION_CACHE_DIR, as a user may.
    configured = jax.config.jax_compilation_cache_dir
    assert configured
    assert CC.enable_compile_cache() == configured
    assert jax.config.jax_compilation_cache_dir == configured


def test_without_a_user_folder_the_cache_goes_to_the_package_folder(monkeypatch, tmp_path):
    monkeypatch.delenv(CC.DISABLE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    before = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        got = CC.enable_compile_cache()
        assert got == str(tmp_path / "asal_batch" / "jax")
        assert jax.config.jax_compilation_cache_dir == got
        assert (tmp_path / "asal_batch" / "jax").is_dir()
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
