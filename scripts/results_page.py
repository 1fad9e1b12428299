"""Write `docs/results.md` from the README's Results section (the README is the source; the
page's figure links are relative to `docs/`). `python scripts/results_page.py --check`
exits 1 if the page is not current (tests/test_readme.py runs the check)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "results.md"


def results_page(readme: str) -> str:
    """The README's `## Results` section up to the next `## ` heading, links rebased."""
    lines = readme.splitlines(keepends=True)
    try:
        start = lines.index("## Results\n")
    except ValueError:
        raise SystemExit("README.md has no '## Results' section") from None
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")),
               len(lines))
    return "".join(lines[start:end]).replace("(docs/figures/", "(figures/")


def main(argv: list[str]) -> int:
    text = results_page((ROOT / "README.md").read_text())
    if "--check" in argv:
        if not PAGE.exists() or PAGE.read_text() != text:
            print(f"{PAGE.relative_to(ROOT)} is not current: run python "
                  "scripts/results_page.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    print(f"wrote {PAGE.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
