"""The README's config reference is the one generated from the schema (it cannot drift)."""

from pathlib import Path

from tdem import config
from tdem.config_reference import END, START, reference_markdown

README = Path(__file__).parents[1] / "README.md"


def test_the_readme_config_reference_equals_the_generated_one():
    text = README.read_text()
    start, end = text.index(START), text.index(END) + len(END)
    assert text[start:end] + "\n" == reference_markdown(), "run `tdem config --reference` and paste it in README"


def test_the_reference_lists_every_viz_key_with_its_default():
    reference = reference_markdown()
    for name, value in config._as_raw(config.VizConfig()).items():
        assert f"| `{name}` |" in reference and f"`{config._toml_value(value)}`" in reference


def test_the_readme_images_exist_and_are_small():
    for name in ("cutaway", "forces", "slice", "rerun"):
        path = README.parent / "docs" / "img" / f"{name}.png"
        assert path.is_file() and path.stat().st_size < 400_000
