"""The README's scripting example runs as written (so it cannot rot): a scene built with
``mi.load_dict``, rendered with the ``apit`` and ``mitsuba`` backends, compared."""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
HEADING = "## Scripting: build a scene, render it with A-PIT, compare with Embree"


def scripting_example() -> str:
    """The first ```python block after the scripting heading."""
    text = README.read_text()
    assert HEADING in text, f"README.md lost its section {HEADING!r}"
    m = re.search(r"```python\n(.*?)```", text[text.index(HEADING):], re.S)
    assert m, "no python code block after the scripting heading"
    return m.group(1)


def test_readme_scripting_example_runs_and_the_backends_agree(capsys):
    code = scripting_example()
    assert "mi.load_dict" in code and '"apit"' in code and "compare_images(" in code
    ns = {"__name__": "readme_example"}
    exec(compile(code, f"{README}:scripting example", "exec"), ns)
    result = ns["result"]
    assert result["pixels"] == 64 * 64
    # Same seed and samples: only a pixel whose hit differs may differ (a tie at an edge).
    assert result["differing_fraction"] <= 1e-3
    assert result["rmse"] < 1e-3 and result["flip_mean"] < 1e-3
    assert "differing pixels" in capsys.readouterr().out
    # The render is a real image, not black: the comparison compared something.
    assert ns["images"]["apit"].mean() > 0.01
