"""SyncConfig's audio search fields are checked before any video is read."""

from __future__ import annotations

from pathlib import Path

import pytest

from sfm_face.capture import sync
from sfm_face.capture.config import SyncConfig
from sfm_face.errors import ConfigError
from sfm_face.workspace import Workspace


@pytest.mark.parametrize("field,value", [("audio_envelope_hz", 0.0), ("audio_fine_segment", 128), ("audio_lobe_s", -1.0)])
def test_bad_audio_search_fields_fail_first_and_write_nothing(tmp_path: Path, field: str, value: float) -> None:
    ws = Workspace(tmp_path / "ws")
    missing = [tmp_path / "phone1.mp4", tmp_path / "phone2.mp4"]  # never opened: the config is checked first
    with pytest.raises(ConfigError, match=field):
        sync.run(missing, ws, SyncConfig(**{field: value}))  # type: ignore[arg-type]
    assert not ws.sync_path.exists()
