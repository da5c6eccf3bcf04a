"""``report/index.html``: one self-contained page with a run's video, plots and summary table.

The page references only files beside it (``run.mp4``, its poster, the PNG plots) by relative URL and carries
its own CSS, with a system font stack: it works opened from the file system with no network (no CDN, no web
fonts, no script).
"""

from __future__ import annotations

import html
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from keyservo.evaluate.video import DETECT_BGR, GOAL_BGR, TRACK_BGR, TRUTH_BGR, VideoResult

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; margin: 0 auto;
       max-width: 1000px; padding: 1rem 1.5rem 3rem; color: #222; background: #fafafa; }
h1 { font-size: 1.5rem; margin: 0.5rem 0; } h2 { font-size: 1.15rem; margin: 1.5rem 0 0.5rem; }
.headline { font-size: 1rem; margin: 0.25rem 0 1rem; }
.ok { color: #17692f; font-weight: 600; } .no { color: #a4161a; font-weight: 600; }
video, img { display: block; max-width: 100%; height: auto; background: #000; }
img { background: #fff; border: 1px solid #ddd; }
figure { margin: 0 0 1rem; } figcaption { font-size: 0.85rem; color: #555; margin-top: 0.25rem; }
.legend span { display: inline-block; margin-right: 1rem; font-size: 0.85rem; }
.legend i { display: inline-block; width: 0.8em; height: 0.8em; border-radius: 50%; margin-right: 0.3em;
            vertical-align: -0.05em; }
table { border-collapse: collapse; font-size: 0.85rem; font-variant-numeric: tabular-nums; }
td, th { border: 1px solid #ddd; padding: 0.2rem 0.6rem; text-align: left; vertical-align: top; }
th { background: #eee; } td:last-child { word-break: break-all; }
.note { color: #555; font-style: italic; }
"""

_MARKS = (("detected", DETECT_BGR, "ring"), ("tracked", TRACK_BGR, "dot, hollow when predicted"),
          ("goal", GOAL_BGR, "star"), ("truth", TRUTH_BGR, "cross, sim only"))


@dataclass(frozen=True)
class PageFigure:
    """One plot on the page: a file beside index.html and its caption."""

    path: Path
    caption: str


def png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of a PNG file, or None when it is not one."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError:
        return None
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


def _url(path: Path, base: Path) -> str:
    return quote(path.relative_to(base).as_posix() if path.is_relative_to(base) else path.name)


def _hex(bgr: tuple[int, int, int]) -> str:
    return "#{2:02x}{1:02x}{0:02x}".format(*bgr)


def _video_section(video: VideoResult | None, base: Path, why_not: str) -> list[str]:
    out = ['<section id="video">', "<h2>Annotated video</h2>"]
    if video is None:
        out.append(f'<p class="note">No video: {html.escape(why_not)}</p>')
        return out + ["</section>"]
    poster = f' poster="{_url(video.poster, base)}"' if video.poster is not None else ""
    out.append(f'<video id="run-video" src="{_url(video.path, base)}"{poster} controls preload="metadata" '
               f'width="{video.width}" height="{video.height}" data-frames="{video.frames}" '
               f'data-rate-hz="{float(video.rate):g}"></video>')
    marks = "".join(f'<span><i style="background:{_hex(c)}"></i>{html.escape(n)} ({html.escape(d)})</span>'
                    for n, c, d in _MARKS)
    side = " Right: the inpainted frame the detector read." if video.side_by_side else ""
    out.append(f'<p class="legend">{marks}</p>')
    out.append(f"<p class=\"note\">{video.frames} camera frames at {float(video.rate):g} Hz "
               f"({video.duration_s:.1f} s), one video frame each.{side}</p>")
    return out + ["</section>"]


def _figure(fig: PageFigure, base: Path) -> str:
    size = png_size(fig.path)
    wh = f' width="{size[0]}" height="{size[1]}"' if size else ""
    cap = html.escape(fig.caption)
    return (f'<figure><img src="{_url(fig.path, base)}" alt="{cap}"{wh}>'
            f"<figcaption>{cap}</figcaption></figure>")


def render_html(*, title: str, headline: Sequence[tuple[str, str, bool | None]], rows: Sequence[tuple[str, str]],
                figures: Sequence[PageFigure], video: VideoResult | None, base: Path, why_no_video: str = "") -> str:
    """The page. ``headline``: (label, value, good?) shown above the video; ``rows``: the summary table."""
    def chip(label: str, value: str, good: bool | None) -> str:
        cls = "" if good is None else f' class="{"ok" if good else "no"}"'
        return f"{html.escape(label)} <span{cls}>{html.escape(value)}</span>"

    parts = ["<!doctype html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{html.escape(title)}</title>", f"<style>{_CSS}</style>", "</head>", "<body>",
             f"<h1>{html.escape(title)}</h1>",
             f'<p class="headline">{" · ".join(chip(*h) for h in headline)}</p>',
             *_video_section(video, base, why_no_video),
             '<section id="plots">', "<h2>Plots</h2>", *(_figure(f, base) for f in figures), "</section>",
             '<section id="summary">', "<h2>Summary</h2>", "<table>", "<tr><th>field</th><th>value</th></tr>",
             *(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in rows),
             "</table>", "</section>", "</body>", "</html>"]
    return "\n".join(parts) + "\n"


def write_html(path: Path, *, title: str, headline: Sequence[tuple[str, str, bool | None]],
               rows: Sequence[tuple[str, str]], figures: Sequence[PageFigure], video: VideoResult | None,
               why_no_video: str = "") -> Path:
    """Write :func:`render_html` to ``path`` (URLs relative to its folder), atomically."""
    text = render_html(title=title, headline=headline, rows=rows, figures=figures, video=video,
                       base=path.parent, why_no_video=why_no_video)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path
