"""rig.toml ``[learning] states``: "auto" (the app's default criterion), a criterion by name
("bic" is the paper's plain BIC) or a number; ``fusion``: "tp-hmm" or "per-frame"; the page and
``teach-app fit`` read the same."""

from __future__ import annotations

import dataclasses
import shutil

import pytest

from teach_app.cli import main
from teach_app.model.selection import CRITERIA, DEFAULT_CRITERION
from teach_app.resources import SHIPPED_SESSIONS_DIR
from teach_app.robot import config
from teach_app.robot.config import LearningDefaults, RigConfigError, _learning, load_rig_config
from teach_app.session import load_session
from teach_app.testing import running_app


def test_the_states_words():
    assert _learning({}, "x") == LearningDefaults(False, None, DEFAULT_CRITERION)
    assert _learning({"states": "auto"}, "x").criterion == DEFAULT_CRITERION
    paper = _learning({"orientation": True, "states": "bic"}, "x")
    assert paper.criterion == "bic" and paper.n_states is None and paper.by_bic and paper.orientation
    for name in CRITERIA:
        assert _learning({"states": name}, "x").criterion == name
    fixed = _learning({"states": 4}, "x")
    assert fixed.n_states == 4 and not fixed.by_bic


def test_the_fusion_words():
    assert _learning({}, "x").fusion == "tp-hmm"
    assert _learning({"fusion": "per-frame", "states": 4}, "x").fusion == "per-frame"
    with pytest.raises(RigConfigError, match=r"rig\.toml: learning\.fusion must be \"tp-hmm\" or \"per-frame\""):
        _learning({"fusion": "product"}, "rig.toml")
    assert all(load_rig_config(robot).learning.fusion == "tp-hmm" for robot in ("wam", "hoap3"))


@pytest.mark.parametrize("bad", [{"states": "many"}, {"states": "BIC"}, {"states": 0}, {"states": 2.5},
                                 {"states": True}, {"states": [3]}, {"orientation": "yes"}, {"k": 3}])
def test_anything_else_is_refused_with_what_to_write(bad):
    with pytest.raises(RigConfigError, match=r"rig\.toml: .*learning.*\"auto\"" if "states" in bad or "k" in bad
                       else r"rig\.toml: learning\.orientation must be true or false"):
        _learning(bad, "rig.toml")


def test_the_shipped_rigs_choose_k_by_the_default_criterion():
    for robot in ("wam", "hoap3"):
        learning = load_rig_config(robot).learning
        assert learning.n_states is None and learning.criterion == DEFAULT_CRITERION
    assert load_rig_config("wam").learning.orientation and not load_rig_config("hoap3").learning.orientation


@pytest.fixture
def rig_says_bic(monkeypatch):
    """Every robot's rig.toml says ``states = "bic"`` and ``fusion = "per-frame"`` (its orientation
    as shipped)."""
    # Imported before config is patched: imported after, it would bind the patched function for
    # good (monkeypatch would "restore" that), and later tests would see states = "bic".
    import teach_app.server.modeling  # noqa: F401

    real = config.load_rig_config

    def patched(name, *args, **kwargs):
        cfg = real(name, *args, **kwargs)
        return dataclasses.replace(cfg, learning=LearningDefaults(cfg.learning.orientation, None, "bic", "per-frame"))

    monkeypatch.setattr(config, "load_rig_config", patched)
    monkeypatch.setattr("teach_app.server.modeling.load_rig_config", patched)


def test_the_page_and_the_cli_read_the_rigs_criterion_and_fusion(rig_says_bic, tmp_path, capsys):
    with running_app(robot="hoap3", new=True, sessions_dir=tmp_path) as app:
        assert app.modeling.criterion == "bic" and app.modeling.by_bic and app.modeling.fusion == "per-frame"
    session = tmp_path / "feeding.h5"
    shutil.copy(SHIPPED_SESSIONS_DIR / "hoap3_feeding.h5", session)
    assert main(["fit", str(session), "--out", str(session)]) == 0
    assert "(bic)" in capsys.readouterr().out
    models = load_session(session).models.values()
    assert {m.settings["chosen_by"] for m in models} == {"bic"} and {m.settings["fusion"] for m in models} == {"per-frame"}
    # A flag still wins over the rig.
    assert main(["fit", str(session), "--states", "3", "--out", str(session)]) == 0
    assert {m.settings["chosen_by"] for m in load_session(session).models.values()} == {"fixed"}
