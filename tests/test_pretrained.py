"""Checkpoints by path or by the name of a shipped pretrained model."""
import pytest

from lgssm_ppl.checkpoint import is_pretrained, pretrained_dir, pretrained_names, resolve_checkpoint


def test_unknown_name_lists_the_shipped_models():
    with pytest.raises(FileNotFoundError, match="no pretrained model of that name ships") as err:
        resolve_checkpoint("no_such_model")
    for name in pretrained_names():
        assert name in str(err.value)


def test_a_folder_is_not_a_checkpoint_and_the_hint_names_the_file(tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="did you mean .*checkpoint.pt"):
        resolve_checkpoint(tmp_path)


def test_an_existing_path_wins_over_a_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pendulum").write_bytes(b"x")  # a file called like a shipped model
    assert resolve_checkpoint("pendulum").resolve() == (tmp_path / "pendulum").resolve()
    assert not is_pretrained(tmp_path / "pendulum")


def test_shipped_models_resolve_by_name_and_are_marked_pretrained():
    for name in pretrained_names():
        path = resolve_checkpoint(name)
        assert path == pretrained_dir() / f"{name}.pt" and is_pretrained(path)
