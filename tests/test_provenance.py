"""A result names the code that made it (sqil_exp/provenance.py): the checkout's short HEAD, marked
"+dirty" when a tracked file of its code differs from it."""
from __future__ import annotations

import subprocess

from sqil_exp import provenance


def _git(root, *args) -> str:
    return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True).stdout.strip()


def test_the_commit_is_head_and_dirty_only_when_tracked_code_changed(tmp_path):
    repo = tmp_path / "repo"
    (repo / "sqil_exp").mkdir(parents=True)
    (repo / "sqil_exp" / "a.py").write_text("x = 1\n")
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    head = _git(repo, "rev-parse", "--short", "HEAD")
    assert provenance.commit(root=repo) == head
    (repo / "notes.txt").write_text("untracked, and not code\n")
    assert provenance.commit(("sqil_exp",), repo) == head
    (repo / "sqil_exp" / "a.py").write_text("x = 2\n")
    assert provenance.commit(("sqil_exp",), repo) == head + "+dirty"


def test_outside_a_checkout_the_commit_is_unknown(tmp_path):
    assert provenance.commit(root=tmp_path) == "unknown"


def test_a_process_keeps_the_commit_of_the_code_it_imported(monkeypatch):
    """A sweep of hours runs the code it imported: a commit landing meanwhile does not change what it records."""
    provenance.loaded_commit.cache_clear()
    monkeypatch.setattr(provenance, "commit", lambda *a, **k: "aaa1111")
    assert provenance.loaded_commit() == "aaa1111"
    monkeypatch.setattr(provenance, "commit", lambda *a, **k: "bbb2222")
    assert provenance.loaded_commit() == "aaa1111"
    provenance.loaded_commit.cache_clear()


def test_a_computed_stage_records_the_cpu_its_wall_time_was_measured_on(tmp_path):
    """``_done.json`` names the CPU beside ``seconds``, so a report's stage times say where they ran."""
    import json
    from dataclasses import dataclass

    from sqil_exp.cache import DONE, Cache

    @dataclass
    class Cfg:
        n: int = 1

    stage = Cache(tmp_path).run("demo", Cfg(), (), lambda out: {})
    meta = json.loads((stage.path / DONE).read_text())
    assert meta["cpu"] == provenance.cpu_model() and "cores" in meta["cpu"] and meta["seconds"] >= 0
