"""The process settings: the guard against jaxlib releases that deadlock MJX on CPU, the compilation cache."""

import importlib.metadata
import os

import pytest

from stmerge_eval import runtime


@pytest.mark.parametrize("version", runtime.DEADLOCKING_JAXLIB)
def test_deadlocking_jaxlib_is_named_with_the_fix(version):
    message = runtime.jaxlib_warning(version)
    assert version in message and "jaxlib<0.10" in message


@pytest.mark.parametrize("version", ["0.9.2", "0.5.3", "0.10.3", None])
def test_other_jaxlib_gives_no_warning(version):
    assert runtime.jaxlib_warning(version) is None


def test_installed_jaxlib_is_not_one_that_deadlocks():
    """The eval extra's pin holds in the environment the suite runs in."""
    assert importlib.metadata.version("jaxlib") not in runtime.DEADLOCKING_JAXLIB


def test_configure_warns_for_a_deadlocking_jaxlib(monkeypatch):
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.10.2")
    with pytest.warns(RuntimeWarning, match="jaxlib 0.10.2 deadlocks"):
        runtime.configure()


def test_configure_keeps_compiled_programs_in_the_users_cache(monkeypatch, tmp_path):
    monkeypatch.delenv(runtime.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    runtime.configure()
    assert os.environ[runtime.CACHE_ENV] == str(tmp_path / "stmerge-jax" / "xla") == runtime.default_cache_dir()


def test_configure_keeps_a_cache_the_caller_named(monkeypatch, tmp_path):
    monkeypatch.setenv(runtime.CACHE_ENV, str(tmp_path / "mine"))
    runtime.configure()
    assert os.environ[runtime.CACHE_ENV] == str(tmp_path / "mine")
