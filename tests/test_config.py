from __future__ import annotations

import pytest

from sfm_face.config import CameraMode, PairMode, SparseConfig, config_from_dict, config_hash
from sfm_face.errors import ConfigError


def test_defaults_hash_is_stable_and_sensitive() -> None:
    a, b = SparseConfig(), SparseConfig()
    assert config_hash(a) == config_hash(b)
    c = config_from_dict(SparseConfig, {"matching": {"ratio": 0.7}})
    assert config_hash(c) != config_hash(a)


def test_config_from_dict_reads_enums_and_nested_sections() -> None:
    cfg = config_from_dict(SparseConfig, {"matching": {"pair_mode": "sequential"}, "mapper": {"camera_mode": "single"}})
    assert cfg.matching.pair_mode is PairMode.SEQUENTIAL
    assert cfg.mapper.camera_mode is CameraMode.SINGLE


@pytest.mark.parametrize(
    "data, fragment",
    [
        ({"matching": {"ratoi": 0.7}}, "unknown option(s) ratoi"),
        ({"bogus": {}}, "unknown option(s) bogus"),
        ({"matching": {"pair_mode": "random"}}, "not one of"),
        ({"features": {"max_sift_features": "many"}}, "expected int"),
    ],
)
def test_config_errors_name_the_key(data: dict, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        config_from_dict(SparseConfig, data)
