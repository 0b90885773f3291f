"""Hostile input: every corpus item gets its documented 4xx problem+json at upload, or is accepted and its job then
succeeds or fails cleanly (a stable code, never internal_error); the process never dies and its memory stays
bounded (decompression bombs are not inflated)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.storage.filenames import sanitize_filename
from tests.reliability import corpus

MAX_RSS_MIB = 1500  # the runner imports torch and the whole pipeline (~500 MiB); a bomb would add GiBs


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus")
    proc = subprocess.run([sys.executable, "-m", "tests.reliability.corpus", str(out), str(out / "report.json")],
                          cwd=corpus.REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]  # the process (a stand-in for the worker) did not die
    return json.loads((out / "report.json").read_text())


@pytest.mark.timeout(320)
@pytest.mark.parametrize("item", corpus.build(), ids=lambda i: i.name)
def test_corpus_item(report, item):
    res = report["results"][item.name]
    outcome = (res["status"], res["code"]) if res["status"] != 201 else corpus.JOB
    assert outcome in item.expect, res
    if res["status"] != 201:
        assert res["content_type"].startswith("application/problem+json"), res
        assert 400 <= res["status"] < 500
    if item.ok_filename and res["status"] == 201:
        name = res["filename"]
        assert name and "/" not in name and "\\" not in name and name not in (".", "..") and "\x00" not in name
        assert len(name.encode()) <= 255 and name == sanitize_filename(name)
        assert not set(name) & set("\u061c\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")
    if "job" in res:
        job = res["job"]
        assert job["status"] in ("succeeded", "failed"), job
        if job["status"] == "failed":
            assert job["error"]["code"] not in ("internal_error", None), job


def test_memory_stays_bounded(report):
    print(f"\ncorpus peak RSS: {report['max_rss_mib']:.0f} MiB")
    assert report["max_rss_mib"] < MAX_RSS_MIB
