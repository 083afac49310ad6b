"""Multi-step jobs taking ``progress(fraction, message)`` and a cancel token (no Qt)."""
