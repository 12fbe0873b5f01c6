"""The compiled-code cache when it cannot be written (a read-only home, a path that is a file)."""

from __future__ import annotations

import logging
import os

from remsa_tune.sim import compiled


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_an_unwritable_cache_falls_back_to_a_private_folder_with_one_warning(tmp_path, monkeypatch):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache should be\n")
    monkeypatch.setenv("REMSA_TUNE_CACHE", str(blocker / "cache"))  # mkdir under a file: ENOTDIR
    seen = _Records()  # on the module's own logger: the CLI's logging set-up (an earlier test's) stops propagation
    compiled._log.addHandler(seen)
    try:
        d1, d2 = compiled.cache_dir(), compiled.cache_dir()
    finally:
        compiled._log.removeHandler(seen)
    assert d1 == d2 and d1.is_dir() and os.access(d1, os.W_OK)
    assert blocker.read_text() == "a file where the cache should be\n"  # nothing written over it
    warnings = [r.getMessage() for r in seen.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(blocker / "cache") in warnings[0] and "REMSA_TUNE_CACHE" in warnings[0]


def test_a_writable_cache_is_used_as_configured(tmp_path, monkeypatch):
    monkeypatch.setenv("REMSA_TUNE_CACHE", str(tmp_path / "c"))
    assert compiled.cache_dir() == tmp_path / "c" and (tmp_path / "c").is_dir()
