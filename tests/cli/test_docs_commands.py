"""The user docs' pages docs/reward.md ("Use the learned reward") and docs/data.md ("Bring your
own demonstrations") hold the commands they document. That every ``bash`` and ``python`` block
runs as written, in order, in a fresh directory per page, is checked from an installed wheel
outside the checkout (tests/deploy/test_wheel.py, with tests/docs_pages.py).

A block right after ``<!-- needs: MODULE -->`` runs only where MODULE imports (the optional
extras); one after ``<!-- not run ... -->`` never does (it needs a package that cannot be
installed beside this project)."""

from __future__ import annotations

from tests.docs_pages import blocks, runnable


def test_pages_have_their_blocks() -> None:
    reward = [code for lang, code, _ in blocks("reward.md") if lang == "bash"]
    assert any("fml reward eval" in c and "--transfer" in c for c in reward)
    data = " ".join(code for lang, code, _ in blocks("data.md") if lang == "bash")
    for command in ("fml import arrays", "fml import minari", "fml import imitation",
                    "fml export minari", "fml inspect"):
        assert command in data
    assert all(runnable(n) or n.startswith(("needs:", "not run")) for page in ("reward.md", "data.md")
               for _, _, n in blocks(page))
