import dataclasses

import pytest

from sufleca.config import AlignerConfig, MatcherConfig, PointAgreementConfig, RansacConfig, VerifyConfig
from sufleca.errors import ConfigError


def test_defaults_follow_method():
    cfg = AlignerConfig()
    assert cfg.matcher.k == 12 and cfg.matcher.max_matches == 256
    assert cfg.filter.beta == 0.25 and cfg.filter.delta == 0.40 and cfg.filter.clique_budget == 20000
    assert cfg.ransac.confidence == 0.999 and cfg.ransac.max_iterations == 300_000
    assert cfg.pool.views.size == 448 and len(cfg.pool.views.azimuths_deg) == 6


def test_unknown_key_names_key_and_valid_ones():
    with pytest.raises(ConfigError, match=r"'kk'.*valid keys: .*k,"):
        MatcherConfig.from_dict({"kk": 3})


def test_nested_from_dict_and_roundtrip():
    cfg = AlignerConfig.from_dict({"matcher": {"method": "nn"}, "filter": {"enabled": False}})
    assert cfg.matcher.method == "nn" and not cfg.filter.enabled
    again = AlignerConfig.from_dict(cfg.to_dict())
    assert again == cfg and again.config_hash() == cfg.config_hash()
    assert cfg.config_hash() != AlignerConfig().config_hash()


def test_nested_unknown_key_fails():
    with pytest.raises(ConfigError, match="RansacConfig"):
        AlignerConfig.from_dict({"ransac": {"iters": 5}})


@pytest.mark.parametrize("bad", [{"method": "knn"}, {"k": 0}, {"nn_min_cosine": 2.0}])
def test_invalid_values(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        MatcherConfig.from_dict(bad)


def test_frozen():
    cfg = RansacConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]


@pytest.mark.parametrize("bad", [{"points": {"turns": 3}}, {"points": {"free_space_weight": -1.0}},
                                 {"points": {"refine_iters": -1}}, {"points": {"max_observed_points": 8}},
                                 {"points": {"margin": 2.0}}, {"render": {"turns": 3}}, {"n_views": 0}])
def test_invalid_verify_values(bad):
    key = next(iter(bad))
    with pytest.raises(ConfigError, match=next(iter(bad[key])) if isinstance(bad[key], dict) else key):
        VerifyConfig.from_dict(bad)


@pytest.mark.parametrize("key", ["turns", "tau_rel", "tau_min", "margin", "free_space_weight", "refine_iters",
                                 "max_surface_points", "max_observed_points"])
def test_the_point_modes_keys_moved_under_verify_points(key):
    """A key of the point-agreement mode at the top of ``verify`` (where it was) is refused with a
    message saying where it went, also inside a whole AlignerConfig; under ``points`` it is read."""
    with pytest.raises(ConfigError, match=rf"VerifyConfig: key '{key}' moved: .*verify\.points\.{key}"):
        AlignerConfig.from_dict({"verify": {key: 1}})
    value = PointAgreementConfig().to_dict()[key]
    assert AlignerConfig.from_dict({"verify": {"points": {key: value}}}).verify.points == PointAgreementConfig()
    assert "turns" not in VerifyConfig().to_dict() and VerifyConfig().to_dict()["points"]["turns"] == 1


def test_verify_active_only_when_it_adds_hypotheses_or_refines():
    assert VerifyConfig().active and not VerifyConfig(enabled=False).active
    # point agreement: views, turns or the translation ICP
    assert not VerifyConfig(mode="points", n_views=1, points=PointAgreementConfig(turns=1, refine_iters=0)).active
    assert VerifyConfig(mode="points", n_views=1, points=PointAgreementConfig(refine_iters=3)).active
    assert VerifyConfig(mode="points", n_views=1, points=PointAgreementConfig(turns=2)).active
    # render-and-compare: views, turns or the refinement
    from sufleca.config import RenderCompareConfig

    assert not VerifyConfig(n_views=1, render=RenderCompareConfig(turns=1, refine_rounds=0)).active
    assert not VerifyConfig(n_views=1, render=RenderCompareConfig(turns=1, refine_top=0)).active
    assert VerifyConfig(n_views=1, render=RenderCompareConfig(turns=1)).active  # it refines
    assert VerifyConfig(n_views=1, render=RenderCompareConfig(turns=2, refine_rounds=0)).active
    with pytest.raises(ConfigError, match="mode"):
        VerifyConfig(mode="pixels")
