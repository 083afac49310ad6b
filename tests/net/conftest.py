"""Fixtures for the networking tests (the peers themselves are in :mod:`peers`)."""

from __future__ import annotations

import pytest

from .peers import running_orthanc, write_series


@pytest.fixture(scope="session")
def ct_series(tmp_path_factory):
    return write_series(tmp_path_factory.mktemp("ct_series"))


@pytest.fixture(scope="module")
def orthanc(tmp_path_factory, ct_series):
    with running_orthanc(tmp_path_factory.mktemp("orthanc"), ct_series["files"]) as peer:
        yield peer
