"""Puppeteer3D engines: importable and usable without HTTP or Celery."""
