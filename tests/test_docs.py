"""The README documents every scene key and every gran-petsc option, as they are now."""

from pathlib import Path

from gran_petsc.options import reference
from gran_petsc.scene import scene_reference

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_readme_has_the_scene_reference():
    assert scene_reference().strip() in README


def test_readme_has_the_option_reference():
    assert reference().strip() in README


def test_readme_gives_the_two_commands():
    assert "./run          #" in README and "./run tests    #" in README
