import sys
import textwrap

import pytest

from lgssm_ppl.plugins import REGISTRIES, Registry, UnknownPluginError


def test_register_and_get():
    reg = Registry("widget", "lgssm_ppl.test_widgets")

    @reg.register("round")
    class Round:
        pass

    assert reg.get("round") is Round
    assert reg.names() == ["round"]
    assert "round" in reg


def test_unknown_name_lists_known():
    reg = Registry("widget", "lgssm_ppl.test_widgets")
    reg.register("round", object)
    with pytest.raises(UnknownPluginError, match=r"unknown widget 'square'.*round"):
        reg.get("square")


def test_duplicate_name_is_an_error():
    reg = Registry("widget", "lgssm_ppl.test_widgets")
    reg.register("round", int)
    with pytest.raises(ValueError, match="already registered"):
        reg.register("round", float)


def test_entry_point_plugin_is_found(tmp_path, monkeypatch):
    """A plugin declared by an installed distribution's entry point is found by name."""
    pkg = tmp_path / "my_widgets.py"
    pkg.write_text("class Hexagon:\n    sides = 6\n")
    dist = tmp_path / "my_widgets-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-widgets\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        textwrap.dedent(
            """\
            [lgssm_ppl.test_widgets]
            hexagon = my_widgets:Hexagon
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = Registry("widget", "lgssm_ppl.test_widgets")
    assert "hexagon" in reg.names()
    assert reg.get("hexagon").sides == 6
    sys.modules.pop("my_widgets", None)


def test_families_exist():
    assert set(REGISTRIES) == {"guide", "likelihood", "dynamics", "novelty", "task"}


def test_a_broken_builtin_module_does_not_hide_the_others(tmp_path, monkeypatch):
    (tmp_path / "good_widgets.py").write_text(
        "from tests_registry_holder import REG\nREG.register('round', int)\n")
    (tmp_path / "bad_widgets.py").write_text("import a_module_that_does_not_exist\n")
    reg = Registry("widget", "lgssm_ppl.test_widgets", ["bad_widgets", "good_widgets"])
    holder = tmp_path / "tests_registry_holder.py"
    holder.write_text("REG = None\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import tests_registry_holder

    tests_registry_holder.REG = reg
    assert reg.get("round") is int
    with pytest.raises(UnknownPluginError, match="bad_widgets failed to import.*a_module_that"):
        reg.get("square")
    for m in ("good_widgets", "bad_widgets", "tests_registry_holder"):
        sys.modules.pop(m, None)
