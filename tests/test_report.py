"""A verification report is a real HTML page: opened in headless Chromium, it shows the decision, its tables and
its plots (the images load)."""

import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PROBE = """<script>
window.addEventListener('load', () => {
  const imgs = [...document.images];
  const b = document.body;
  b.setAttribute('data-images', imgs.filter(i => i.complete && i.naturalWidth > 0).length + '/' + imgs.length);
  b.setAttribute('data-decision', (document.getElementById('decision') || {}).textContent || '');
  b.setAttribute('data-tables', document.querySelectorAll('table').length);
});
</script>"""


class Tags(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.imgs = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.imgs.append(dict(attrs)["src"])


@pytest.fixture(scope="module")
def html_report(smoke_demo, smoke_cfg, tmp_path_factory):
    from guardvla.cli.main import main

    out = Path(smoke_cfg.output_dir) / smoke_cfg.name
    dest = tmp_path_factory.mktemp("report") / "watermarked"
    base = ["--preset", "smoke", "--set", f"output_dir={smoke_cfg.output_dir}", "--set",
            f"cache_dir={smoke_cfg.cache_dir}"]
    assert main(["verify", *base, "--suspect", str(out / "models" / "watermarked" / "final"), "--key",
                 str(out / "key"), "--out", str(dest), "--format", "html", "--no-log", "--no-progress"]) == 0
    return dest / "report.html", json.loads((dest / "result.json").read_text())


def test_the_html_report_is_html_not_markdown(html_report):
    path, rec = html_report
    text = path.read_text()
    parser = Tags()
    parser.feed(text)
    assert {"table", "h1", "ul", "img"} <= set(parser.tags)
    assert not re.search(r"^\s*(#|\|)", re.sub(r"<[^>]+>", "\n", text), re.M), "literal Markdown in the page"
    assert f'id="decision"' in text and rec["decision"] in text
    assert all((path.parent / src).is_file() for src in parser.imgs) and len(parser.imgs) == 2


@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (scripts/install.sh --dev installs it)")
def test_the_html_report_renders_in_headless_chromium(html_report, tmp_path):
    path, rec = html_report
    probe = path.with_name("probe.html")
    probe.write_text(path.read_text().replace("</body>", PROBE + "</body>"))
    profile = tmp_path / "profile"
    res = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                          "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
                          f"--user-data-dir={profile}", "--virtual-time-budget=5000", "--dump-dom",
                          probe.as_uri()], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", res.stdout)
    assert body, res.stdout[:2000]
    attrs = dict(re.findall(r'(data-[a-z]+)="([^"]*)"', body.group(1)))
    assert attrs.get("data-decision") == rec["decision"], attrs
    assert int(attrs.get("data-tables", 0)) >= 2, attrs
    loaded, total = attrs.get("data-images", "0/0").split("/")
    assert loaded == total and int(total) == 2, attrs
