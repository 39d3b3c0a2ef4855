"""docs/api.md runs: its python code blocks, executed top to bottom in one namespace in a temporary folder."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOC = Path(__file__).parent.parent / "docs" / "api.md"


def code_blocks(text: str) -> list[tuple[int, str]]:
    """(first line number, source) of every ```python block of a markdown text."""
    out = []
    for m in re.finditer(r"^```python\n(.*?)^```", text, flags=re.DOTALL | re.MULTILINE):
        out.append((text[: m.start()].count("\n") + 2, m.group(1)))
    return out


def test_the_doc_has_its_examples():
    blocks = code_blocks(DOC.read_text())
    assert len(blocks) >= 7
    text = "\n".join(src for _, src in blocks)
    for name in ("api.open_store", "s.ids", ".sdf(", ".touches(", ".charts(", ".latents(", ".view(",
                 "simulate_grasp", "TouchDataset", "TSDFDataset", "Touch2ShapePipeline"):
        assert name in text, name


@pytest.mark.slow
def test_api_doc_examples_run(tmp_path, monkeypatch, one_thread):
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "api_doc"}
    for line, src in code_blocks(DOC.read_text()):
        code = compile("\n" * (line - 1) + src, str(DOC), "exec")  # tracebacks point at docs/api.md lines
        exec(code, ns)
    assert (tmp_path / "api-demo" / "demo.zarr" / "zarr.json").is_file()
