"""The editor's test data: a two-expression virtual subject and one session over it (256 px maps)."""

from __future__ import annotations

import pytest

from scanrig.editor import EditorServer, EditorSession
from scanrig.synth import synthesize

from _editor import RESOLUTION



@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """A scans folder (neutral, jawOpen) with ground truth in ``groundtruth/``."""
    folder = tmp_path_factory.mktemp("editor") / "scans"
    synthesize(folder, subject="builtin", expressions=["neutral", "jawOpen"], seed=0)
    return folder


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """The sessions' shared cache folder (the neutral is computed once per module)."""
    return tmp_path_factory.mktemp("editor-work")


@pytest.fixture(scope="module")
def session(scans, work):
    with EditorSession(scans, resolution=RESOLUTION, work_dir=work) as s:
        yield s


@pytest.fixture(scope="module")
def server(session):
    """The editor's server over :func:`session`, on 127.0.0.1."""
    srv = EditorServer(session).start()
    yield srv
    srv.stop()
