"""Training configs shipped with the package: found by name, from the checkout and from an installed wheel;
the wheel's metadata (typed packages, authors, classifiers) and CITATION.cff."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from labelgen.errors import ConfigError
from trainer.config import config_file, load_train_config, shipped_configs

ROOT = Path(__file__).resolve().parents[2]
PIP = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]


def test_a_shipped_config_is_found_by_name():
    assert sorted(shipped_configs()) == ["demo", "synth-long"]
    cfg = load_train_config("demo", {"steps": 5})
    assert (cfg.steps, cfg.batch_size, cfg.model.in_channels) == (5, 8, 2)
    assert load_train_config("synth-long").steps == 4000


def test_an_unknown_setting_with_a_newline_in_its_name_stays_one_line(tmp_path):
    """Found by the long fuzz profile: a YAML key '\\n' under model was echoed raw, on two lines."""
    (tmp_path / "odd.yaml").write_text('model: {"\\n": 1, "a\\tb": 2}\n')
    with pytest.raises(ConfigError) as caught:
        load_train_config(tmp_path / "odd.yaml")
    message = str(caught.value)
    assert "\n" not in message and "unknown setting model.'\\n', model.'a\\tb';" in message
    (tmp_path / "device.yaml").write_text('device: "\\n"\n')  # also found by it: a value is quoted too
    with pytest.raises(ConfigError, match=r"device: expected auto, cpu, cuda or cuda:N, found '\\n'$"):
        load_train_config(tmp_path / "device.yaml")


def test_a_file_path_wins_and_an_unknown_name_lists_the_shipped_ones(tmp_path, monkeypatch):
    (tmp_path / "mine.yaml").write_text("steps: 7\n")
    assert load_train_config(tmp_path / "mine.yaml").steps == 7
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").write_text("steps: 3\n")
    assert config_file("demo") == Path("demo")  # a file of that name in the working folder
    with pytest.raises(ConfigError, match=r"demo2: no such config file.*\(shipped: demo, synth-long\)"):
        config_file("demo2")
    with pytest.raises(ConfigError, match="config file is missing"):
        load_train_config("configs/demo.yaml")  # a path is never taken for a name


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The project's wheel, built offline from a copy of the packaging files and both packages."""
    pytest.importorskip("setuptools", reason="building the wheel without network needs setuptools installed")
    tmp_path = tmp_path_factory.mktemp("wheel")
    source = tmp_path / "src"
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, source / name)
    for package in ("labelgen", "trainer"):
        shutil.copytree(ROOT / package, source / package, ignore=shutil.ignore_patterns("__pycache__"))
    build = [*PIP, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "dist"), str(source)]
    subprocess.run(build, check=True, capture_output=True, cwd=tmp_path)
    (built,) = (tmp_path / "dist").glob("deepvio-*.whl")
    return built


def _metadata(wheel: Path) -> tuple[list[str], str]:
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        return names, archive.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()


def test_the_wheel_is_typed_and_says_who_made_it_as_the_citation_file_does(wheel):
    import yaml

    names, metadata = _metadata(wheel)
    assert {"labelgen/py.typed", "trainer/py.typed"} <= set(names)
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    (author,) = [a["name"] for a in citation["authors"]]
    assert f"Author: {author}" in metadata and f"Maintainer: {author}" in metadata
    assert f"Version: {citation['version']}" in metadata and f"License-Expression: {citation['license']}" in metadata
    assert "Classifier: Typing :: Typed" in metadata and "Classifier: Intended Audience :: Science/Research" in metadata
    assert "visual-inertial odometry" in next(line for line in metadata.splitlines() if line.startswith("Keywords:"))
    (paper,) = citation["references"]
    assert paper["title"].startswith("DeepVIO: Self-supervised Deep Learning of Monocular Visual Inertial Odometry")
    assert [a["family-names"] for a in paper["authors"]] == ["Han", "Lin", "Du", "Lian"] and paper["year"] == 2019
    assert "Project-URL" not in metadata  # no address is claimed that the project does not have


def test_the_wheel_ships_the_configs_and_the_licence(wheel, tmp_path):
    names, metadata = _metadata(wheel)
    assert {"trainer/configs/demo.yaml", "trainer/configs/synth-long.yaml"} <= set(names)
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "License-Expression: MIT" in metadata
    target = tmp_path / "site"
    subprocess.run([*PIP, "install", "--no-deps", "--target", str(target), str(wheel)], check=True, capture_output=True)
    probe = "from trainer.config import config_file, load_train_config; print(config_file('demo')); "
    probe += "print(load_train_config('demo').steps)"
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"}
    found = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert found.returncode == 0, found.stderr
    path, steps = found.stdout.split()
    assert Path(path) == target / "trainer" / "configs" / "demo.yaml" and steps == "800"
