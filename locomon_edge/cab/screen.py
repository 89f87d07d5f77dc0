"""What the driver sees: :func:`render_text` returns the screen as text (tests assert on it),
:func:`build` the rich renderable for the terminal. rich (the ``[ground]`` extra) is imported
inside the functions.
"""

from __future__ import annotations

import io
import time

from .model import CabState, fmt_age, no_data_reason

STATUS_STYLE = {"OK": "green", "watch": "yellow", "fault": "bold red", "settling": "cyan",
                "not identifiable": "dim", "not resolvable": "dim", "sensor fault": "magenta", "no data": "dim"}


def _any_lost(h) -> bool:
    h = h or {}
    imp = (h.get("implausible_frames") or {}).get("total") if isinstance(h.get("implausible_frames"), dict) else 0
    ovf = h.get("can_rx_overflow") if isinstance(h.get("can_rx_overflow"), dict) else {}
    return bool(imp) or any(isinstance(v, (int, float)) and v > 0 for v in ovf.values())


def _alarm_text(state: CabState, a: dict, width: int):
    """One alarm: severity, bogie, components, condition and the ratio read, then the advice: on
    the same line when it fits in ``width``, else on the next lines, wrapped as words."""
    from rich.text import Text

    quiet = state.silenced(a)
    sev = str(a.get("severity", "?")).upper() + (" (ack)" if quiet else "")
    style = "dim" if quiet else ("bold white on red" if a.get("severity") == "critical" else "bold yellow")
    ratio = a.get("ratio")
    t = Text()
    t.append(sev, style=style)
    t.append(f"  bogie {a.get('bogie') or '-'}  ")
    t.append(", ".join(a.get("components") or ()) or "-")
    t.append(f"  {a.get('condition', '')}")
    if ratio is not None:
        t.append(f", reads {100 * ratio:.0f} %")
    advice = " ".join(str(a.get("advice", "")).split())
    if advice:
        t.append("  " if len(t.plain) + 2 + len(advice) <= width else "\n")
        t.append(advice, style="dim" if quiet else "bold")
    return t


def _fmt_up(s) -> str:
    try:
        s = int(float(s))
    except (TypeError, ValueError):
        return "?"
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _si(v, unit: str | None) -> str:
    if v is None:
        return "-"
    a = abs(v)
    for f, p in ((1e6, "M"), (1e3, "k")):
        if a >= f:
            return f"{v / f:.3g} {p}{unit or ''}"
    return f"{v:.3g} {unit or ''}".strip()


def build(state: CabState, now: float | None = None, now_utc: float | None = None, width: int = 160):
    """The screen as a rich renderable (bogies side by side from ``width`` 150 on)."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    now = time.monotonic() if now is None else now
    now_utc = time.time() if now_utc is None else now_utc
    parts = []
    link, link_text = state.link(now)
    head = Text()
    head.append(f"LOCOMON  {state.vehicle}  ", style="bold")
    head.append(time.strftime("%H:%M:%S UTC", time.gmtime(now_utc)) + "  ")
    head.append(link_text, style="green" if link == "ok" else "bold white on red")
    counters = state.counters()
    if counters:
        head.append("  " + counters, style="yellow" if _any_lost(state.health) else "")
    parts.append(head)
    if state.hint and link != "ok":
        parts.append(Text(state.hint, style="bold yellow"))
    h = state.health or {}
    ht = Text()
    if h:
        ob = h.get("outbox") or {}
        sens = h.get("sensors") or {}
        faults = sens.get("faults") if isinstance(sens, dict) else None
        bad_sensors = [f"{k} {v}" for k, v in faults.items()] if isinstance(faults, dict) else []
        ht.append(f"daemon {h.get('software_version', '?')} up {_fmt_up(h.get('uptime_s'))}, "
                  f"{h.get('frame_rate_hz', '?')} frames/s, cpu {h.get('cpu_pct', '?')} %, "
                  f"outbox queue {ob.get('queue_depth', '?')}, clock {'sync' if h.get('clock_synchronised') else 'NOT SYNC'}"
                  f", health {fmt_age(None if state.last_health is None else now - state.last_health)} ago")
        bg = h.get("bogies") or {}
        if bg.get("not_instrumented"):  # a vehicle monitored on some bogies only: say which
            ht.append(f"  bogies monitored: {', '.join(bg.get('monitored') or ()) or 'none'} "
                      f"({', '.join(bg['not_instrumented'])} not instrumented)")
        if bad_sensors:
            ht.append(f"  sensor faults: {', '.join(bad_sensors[:4])}" + (" ..." if len(bad_sensors) > 4 else ""),
                      style="magenta")
    else:
        ht.append("daemon health: none received yet")
    if state.restarted_at is not None and now - state.restarted_at < 60:
        ht.append(f"  DAEMON RESTARTED {fmt_age(now - state.restarted_at)} ago", style="bold yellow")
    if state.epoch_changed_at is not None and now - state.epoch_changed_at < 60:
        ht.append(f"  VEHICLE COMPUTER STATE RESET {fmt_age(now - state.epoch_changed_at)} ago: earlier alarms are "
                  "kept at the depot and raised again here while the fault persists", style="bold yellow")
    parts.append(ht)

    numbered = state.numbered()
    if numbered:
        at = Table.grid(expand=True, padding=(0, 1))
        at.add_column(justify="right", no_wrap=True, width=2)
        at.add_column(ratio=1)
        for i, a in numbered:
            at.add_row(str(i), _alarm_text(state, a, width - 8))
        title = f"ACTIVE ALARMS ({len(numbered)})  - press 1-9 to acknowledge, a = first unacknowledged"
        if width < len(title) + 6:
            title = f"ACTIVE ALARMS ({len(numbered)}) - keys 1-9 / a: acknowledge"
        body = at
    else:
        if state.last_update is None and not state.outbox_next:
            title, body = "NO ALARMS KNOWN", Text("nothing received from the vehicle computer yet", style="yellow")
        else:
            title, body = "NO ACTIVE ALARMS", Text("all monitored components OK or being assessed", style="green")
    parts.append(Panel(body, title=title, border_style="red" if any(not state.silenced(a) for _, a in numbered)
                       else ("yellow" if state.last_update is None else "green")))

    bogies = sorted({k[0] for k in state.estimates})
    panels = []
    for b in bogies:
        t = Table(expand=True, show_edge=False, pad_edge=False, box=None)
        for col, mw in (("mod", 3), ("estimate", 8), ("status", 16), ("%", 4), ("value", 11), ("reference", 11)):
            if col == "status":  # a no-data reason wraps as words
                t.add_column(col, overflow="fold", min_width=mw, max_width=40)
            else:
                t.add_column(col, overflow="ellipsis", no_wrap=True, min_width=mw)
        last_module = None
        for (bb, m, n), e in sorted(state.estimates.items()):
            if bb != b:
                continue
            st = state.status(e)
            r = e.get("ratio")
            shown = no_data_reason(e) or st  # no value: its reason (next to the dash), whatever the status
            t.add_row(m[:3] if m != last_module else "", n, Text(shown, style=STATUS_STYLE.get(st, "")),
                      "-" if r is None else f"{100 * r:.0f}", _si(e.get("estimate"), e.get("unit")),
                      _si(e.get("reference"), e.get("unit")))
            last_module = m
        panels.append(Panel(t, title=f"BOGIE {b}"))
    if panels and width >= 150:
        grid = Table.grid(expand=True)
        for _ in panels:
            grid.add_column(ratio=1)
        grid.add_row(*panels)
        parts.append(grid)
    elif panels:
        parts.extend(panels)
    else:
        parts.append(Text("no estimates received yet", style="dim"))
    return Group(*parts)


def render_text(state: CabState, now: float | None = None, now_utc: float | None = None, width: int = 160) -> str:
    """The screen as plain text (what a test asserts on)."""
    from rich.console import Console

    buf = io.StringIO()
    Console(file=buf, width=width, color_system=None, force_terminal=False, legacy_windows=False).print(
        build(state, now, now_utc, width))
    return buf.getvalue()
