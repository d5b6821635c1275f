"""``python docs/check_site.py``: check the built docs site, statically and in headless Chromium.

Run by ``nox -s docs`` after ``mkdocs build --strict``. Two parts:

1. **Links** (no browser): every ``href`` and ``src`` in every built HTML page that points
   inside the site must name a file of the site, and its ``#anchor``, if any, an ``id``
   on that page.
2. **Browser**: the site is served on a free local port and opened in headless Chromium
   (the system's ``chromium``, driven by Playwright's Python client; Playwright's own
   browser download is never used). Every page must load with no console error, no page
   error and no failed request; the index and one page of each kind (a protocol card, a
   method card, a README page, the figures, the API reference) must show what that kind
   holds; the search box must find PaCo by name. Screenshots of the index and of a
   protocol page are written to ``--screenshots``.

Without Chromium the browser part fails, saying so, unless ``TACO_BENCH_DOCS_NO_BROWSER=1``
allows skipping it (the link check still runs). ``TACO_BENCH_CHROMIUM`` names another
binary. Exit 0 when every check passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import os
import shutil
import sys
import threading
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urldefrag, urljoin, urlparse

REPO = Path(__file__).resolve().parents[1]
SKIP_ENV = "TACO_BENCH_DOCS_NO_BROWSER"
# One page of each kind, and what it must show: (path, CSS selector, text it holds).
KINDS = (
    ("index.html", "h1", "taco-bench"),
    ("getting-started/index.html", "pre", "python -m taco_bench.evaluate"),
    ("environments/index.html", "article", "TaCoBench/MT10-v0"),
    ("protocols/transfer-3to1/index.html", "table", "total_env_steps"),
    ("methods/paco/index.html", "table", "num_param_sets"),
    ("running/index.html", "article", "--engine slurm"),
    ("submitting/index.html", "h1", "Submitting a method"),
    ("api/method/index.html", ".doc-class", "Method"),
)
FIGURES_PAGE = "statistics/index.html"
PROTOCOL_PAGE = "protocols/transfer-3to1/index.html"


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []
        self.ids: set[str] = set()

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if name == "id" and value:
                self.ids.add(value)
            if value and (name == "src" or (name == "href" and tag in ("a", "link"))):
                self.links.append(value)


@functools.cache
def _parse(path: Path) -> _Links:
    parser = _Links()
    parser.feed(path.read_text(errors="replace"))
    return parser


def _target(site: Path, url_path: str) -> Path | None:
    """The file a site URL path serves (a folder serves its index.html), or None."""
    path = site / unquote(url_path).lstrip("/")
    if path.is_dir():
        path = path / "index.html"
    return path if path.is_file() else None


def check_links(site: Path) -> list[str]:
    """Every internal link and anchor of the built HTML, resolved against the files."""
    problems = []
    pages = sorted(site.rglob("*.html"))
    for page in pages:
        if page.name == "404.html":  # served for any missing path: its links are absolute
            continue
        base = "/" + page.relative_to(site).as_posix()
        for link in _parse(page).links:
            if urlparse(link).scheme or link.startswith(("//", "mailto:", "data:")):
                continue
            url, anchor = urldefrag(urljoin(base, link))
            target = _target(site, urlparse(url).path)
            where = f"{page.relative_to(site)}: {link}"
            if target is None:
                problems.append(f"{where}: no such file in the site")
            elif anchor and target.suffix == ".html" and unquote(anchor) not in _parse(target).ids:
                problems.append(f"{where}: {target.relative_to(site)} has no id '{anchor}'")
    print(f"links: {len(pages)} pages, "
          f"{sum(len(_parse(p).links) for p in pages)} links and sources checked, "
          f"{len(problems)} broken")
    return problems


def find_chromium() -> str | None:
    named = os.environ.get("TACO_BENCH_CHROMIUM")
    if named:
        return named if Path(named).is_file() else None
    for candidate in ("chromium", "chromium-browser"):
        if found := shutil.which(candidate):
            return found
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


def check_browser(site: Path, chromium: str, screenshots: Path) -> list[str]:
    from playwright.sync_api import sync_playwright

    handler = functools.partial(_Quiet, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    root = f"http://127.0.0.1:{server.server_address[1]}/"
    problems: list[str] = []
    pages = sorted(p.relative_to(site).as_posix() for p in site.rglob("*.html")
                   if p.name != "404.html")
    screenshots.mkdir(parents=True, exist_ok=True)
    try:
        with sync_playwright() as playwright:
            # --no-sandbox: CI runs as root, where Chromium's sandbox refuses to start
            browser = playwright.chromium.launch(executable_path=chromium, headless=True,
                                                 args=["--no-sandbox"])
            print(f"browser: {chromium} (Chromium {browser.version}), site at {root}")
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            events: list[str] = []
            page.on("console", lambda m: events.append(f"console {m.type}: {m.text}")
                    if m.type == "error" else None)
            page.on("pageerror", lambda e: events.append(f"page error: {e}"))
            # ERR_ABORTED: a request still in flight when the next page is opened (a
            # missing file shows as its HTTP status instead)
            page.on("requestfailed", lambda r: events.append(
                f"request failed: {r.url} ({r.failure})")
                if "ERR_ABORTED" not in (r.failure or "") else None)
            page.on("response", lambda r: events.append(f"HTTP {r.status}: {r.url}")
                    if r.status >= 400 else None)

            def visit(path: str, until: str = "networkidle") -> None:
                events.clear()
                response = page.goto(root + path, wait_until=until)
                if response is None or not response.ok:
                    problems.append(f"{path}: HTTP {response.status if response else '?'}")
                problems.extend(f"{path}: {event}" for event in events)

            for path in pages:  # every page: loads, and logs no error
                visit(path, "load")
            print(f"browser: {len(pages)} pages loaded")
            for path, selector, text in KINDS:
                visit(path)
                shown = page.locator(selector).filter(has_text=text)
                if shown.count() == 0 or not shown.first.is_visible():
                    problems.append(f"{path}: no visible {selector} holding '{text}'")
            visit(FIGURES_PAGE)
            images = page.eval_on_selector_all(
                "article img", "imgs => imgs.map(i => [i.getAttribute('src'), i.naturalWidth])")
            if not images:
                problems.append(f"{FIGURES_PAGE}: no figure")
            problems += [f"{FIGURES_PAGE}: figure {src} did not render"
                         for src, width in images if not width]
            print(f"browser: {len(KINDS) + 1} pages of each kind checked, "
                  f"{len(images)} figures rendered")

            visit("index.html")
            page.screenshot(path=str(screenshots / "index.png"), full_page=True)
            box = page.locator("input[data-md-component='search-query']")
            box.click()
            box.press_sequentially("PaCo", delay=50)  # as a user types
            # a result that is the PaCo method's own page, titled with its name
            result = page.locator(".md-search-result__item").filter(
                has=page.locator("a[href*='methods/paco']")).filter(has_text="PaCo")
            try:
                result.first.wait_for(state="visible", timeout=15_000)
                print(f"search: 'PaCo' gives {page.locator('.md-search-result__item').count()}"
                      f" results, the first '{result.first.inner_text().splitlines()[0]}'")
            except Exception:  # playwright's TimeoutError
                problems.append("search: typing 'PaCo' in the search box shows no result "
                                "linking to the PaCo method's page within 15 s")
            page.screenshot(path=str(screenshots / "search-paco.png"))
            problems.extend(f"index.html (search): {event}" for event in events)
            visit(PROTOCOL_PAGE)
            page.screenshot(path=str(screenshots / "protocol-transfer-3to1.png"), full_page=True)
            print("screenshots: " + ", ".join(str(p) for p in sorted(screenshots.glob("*.png"))))
            browser.close()
    finally:
        server.shutdown()
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python docs/check_site.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", default=str(REPO / "build" / "site"),
                        help="the built site (mkdocs.yml's site_dir)")
    parser.add_argument("--screenshots", default=str(REPO / "docs" / "screenshots"),
                        help="folder for the screenshots")
    args = parser.parse_args(argv)
    site = Path(args.site)
    if not (site / "index.html").is_file():
        print(f"{site} holds no built site: run `mkdocs build` first", file=sys.stderr)
        return 1
    problems = check_links(site)
    chromium = find_chromium()
    if chromium is None:
        message = ("browser: no chromium found (looked for TACO_BENCH_CHROMIUM, chromium, "
                   "chromium-browser, /usr/bin/chromium); install it (Debian: "
                   "`apt-get install -y chromium`)")
        if os.environ.get(SKIP_ENV) == "1":
            print(f"{message}. SKIPPED the browser checks, as {SKIP_ENV}=1 allows",
                  file=sys.stderr)
        else:
            problems.append(f"{message}, or set {SKIP_ENV}=1 to skip the browser checks")
    else:
        problems += check_browser(site, chromium, Path(args.screenshots))
    for problem in problems:
        print(f"FAIL {problem}", file=sys.stderr)
    skipped = " (browser checks SKIPPED)" if chromium is None and not problems else ""
    print(f"docs site check: {'FAILED, ' + str(len(problems)) + ' problems' if problems else 'ok'}"
          f"{skipped}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
