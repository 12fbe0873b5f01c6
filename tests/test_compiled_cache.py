"""The compiled-code cache when it cannot be written (a read-only home, a path that is a file)."""

from __future__ import annotations

import logging
import os

from remsa_tune.sim import compiled


def test_an_unwritable_cache_falls_back_to_a_private_folder_with_one_warning(tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache should be\n")
    monkeypatch.setenv("REMSA_TUNE_CACHE", str(blocker / "cache"))  # mkdir under a file: ENOTDIR
    with caplog.at_level(logging.WARNING, logger="remsa_tune.sim.compiled"):
        d1, d2 = compiled.cache_dir(), compiled.cache_dir()
    assert d1 == d2 and d1.is_dir() and os.access(d1, os.W_OK)
    assert blocker.read_text() == "a file where the cache should be\n"  # nothing written over it
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(blocker / "cache") in warnings[0] and "REMSA_TUNE_CACHE" in warnings[0]


def test_a_writable_cache_is_used_as_configured(tmp_path, monkeypatch):
    monkeypatch.setenv("REMSA_TUNE_CACHE", str(tmp_path / "c"))
    assert compiled.cache_dir() == tmp_path / "c" and (tmp_path / "c").is_dir()
