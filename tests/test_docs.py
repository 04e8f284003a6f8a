"""A house a newcomer can read (issue 12, item 7): ``docs/architecture.md`` draws the data
flow as text, names every module with a line of its own, and says where to add a backend,
a structure method and a study; the README's first screen points at it. Read from the
files, so a new module without its line fails here."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"


def test_data_flow_picture_has_every_step_in_order():
    text = DOC.read_text()
    picture = text.split("```")[1]
    steps = ["scene", "triangles", "fragments", "trees", "walk", "integrator", "images",
             "report"]
    firsts = [re.search(rf"^\s*{s}\b", picture, re.M) for s in steps]
    assert all(firsts), [s for s, m in zip(steps, firsts) if not m]
    assert [m.start() for m in firsts] == sorted(m.start() for m in firsts)


def test_every_module_has_its_line():
    """Each module of apit_drjit, apit_ref (with cases/) and plugin/ appears in a table row
    of its own, and each study script of experiments/ is named."""
    text = DOC.read_text()
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    named = {re.match(r"\| `([^`]+)`", r).group(1) for r in rows}
    missing = []
    for folder in ("apit_drjit", "apit_ref", "plugin"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).as_posix()
            if path.name == "__init__.py" and folder != "plugin":
                continue
            if rel not in named:
                missing.append(f"{folder}/{rel}")
    for path in sorted((ROOT / "experiments").glob("*")):
        if path.suffix in (".py", ".sh") and f"`{path.name}`" not in text:
            missing.append(f"experiments/{path.name}")
    assert not missing, f"modules without their line in {DOC.name}: {missing}"


def test_where_to_add_a_backend_a_structure_method_a_study():
    text = DOC.read_text()
    for what in ("a backend", "a structure method", "a study"):
        assert re.search(rf"^- \*\*{what}\*\*", text, re.M), what


def test_readme_first_screen_points_at_the_map():
    first_screen = "\n".join((ROOT / "README.md").read_text().splitlines()[:30])
    assert "docs/architecture.md" in first_screen
