"""Check a built HTML site: every internal link and image points at a file that exists.

Usage: python .ci/check_site.py SITE_DIR  (exit 1 with one line per broken reference)."""

import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse


class References(HTMLParser):
    def __init__(self):
        super().__init__()
        self.found: list[tuple[str, str]] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "a" and attrs.get("href"):
            self.found.append(("link", attrs["href"]))
        elif tag == "img" and attrs.get("src"):
            self.found.append(("image", attrs["src"]))


def broken(site: Path) -> list[str]:
    out = []
    pages = sorted(site.rglob("*.html"))
    for page in pages:
        parser = References()
        parser.feed(page.read_text(encoding="utf-8", errors="replace"))
        for kind, ref in parser.found:
            url = urlparse(ref)
            if url.scheme or url.netloc or ref.startswith(("#", "mailto:", "data:")):
                continue
            target = (page.parent / unquote(url.path)).resolve()
            if url.path and not target.exists():
                out.append(f"{page.relative_to(site)}: {kind} {ref} -> missing")
    if not pages:
        out.append("no HTML pages found")
    return out


if __name__ == "__main__":
    site = Path(sys.argv[1])
    problems = broken(site)
    for line in problems:
        print(line)
    print(f"checked {len(list(site.rglob('*.html')))} pages: {len(problems)} broken references")
    sys.exit(1 if problems else 0)
