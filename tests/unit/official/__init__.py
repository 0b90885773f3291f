"""Equivalence with the official Puppeteer code, on the tiny models of tests/fixtures/puppeteer_compat (copies of
shared/reference/puppeteer_compat, checked byte-identical when ../shared is there)."""
from pathlib import Path

FIX = Path(__file__).resolve().parents[2] / "fixtures" / "puppeteer_compat"
SHARED = Path(__file__).resolve().parents[4] / "shared" / "reference" / "puppeteer_compat"
ATOL = 1e-5  # float32, as the reference
