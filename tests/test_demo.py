import pytest

from stereo_unc.demo import main


def test_help_prints_usage_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    main(["--help"])
    assert "usage: python -m stereo_unc.demo" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []


def test_an_option_in_place_of_the_folder_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["--weights", "sgbm"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "output folder" in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []
