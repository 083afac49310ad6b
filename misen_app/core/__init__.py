"""Algorithms and data models: geometry, registration, error theory, landmarks, planning (no Qt)."""
