"""Outgoing webhooks: Standard Webhooks signing (signing.py), delivery with retries and an SSRF guard (delivery.py)."""
