"""The landing page at ``/``: scene list, links to the viewers and the API docs (static HTML, no scripts)."""
from __future__ import annotations

from html import escape

from viewers.backend import SceneSummary


def _not_started(name: str, problems: dict[str, str]) -> str:
    reason = problems.get(name)
    if reason is None:
        return f"{name} viewer not started"
    return f'{name} viewer not started: <span class="problem" id="{name}-problem">{escape(reason)}</span>'


def landing_html(title: str, status: str, scenes: list[SceneSummary], viser_url: str | None,
                 rerun_url: str | None, problems: dict[str, str] | None = None) -> str:
    """``problems``: viewer name -> why it is not running (shown in place of its link)."""
    problems = problems or {}
    rows = "\n".join(
        f"<tr><td>{escape(s.name)}</td><td><code>{escape(s.token)}</code></td><td>{len(s.sample_tokens)}</td>"
        f"<td><a href=\"/api/scenes/{escape(s.token)}/samples\">samples</a>"
        + (f" · <a href=\"/api/samples/{escape(s.sample_tokens[0])}/bev/map_pred.png\">map of the first</a>"
           if s.sample_tokens else "") + "</td></tr>"
        for s in scenes)
    viser = (f'<a id="viser-link" href="{escape(viser_url)}">viser 3D viewer</a>' if viser_url
             else _not_started("viser", problems))
    rerun = (f'<a id="rerun-link" href="{escape(rerun_url)}">rerun web viewer (live)</a>' if rerun_url
             else _not_started("rerun", problems))
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{escape(title)}</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;max-width:70em}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:.3em .6em;text-align:left}}.status{{color:#555}}
.problem{{color:#a00}}</style></head>
<body><h1>{escape(title)}</h1>
<p class="status">{escape(status)}</p>
<ul><li>{viser}</li><li>{rerun}</li><li><a href="/docs">API (OpenAPI)</a></li></ul>
<h2>Scenes</h2>
<table id="scenes"><tr><th>name</th><th>token</th><th>samples</th><th></th></tr>
{rows}
</table></body></html>"""
