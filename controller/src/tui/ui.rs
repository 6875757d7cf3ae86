//! Rendering: `impl Widget for &App` draws the whole screen from the state, and nothing else.
//!
//! Layout, top to bottom: the title bar with the E-stop key (always on screen), the axes panel beside the
//! IMU panel, with `--procedure` the procedure panel beside the results panel, the log panel, the status
//! line, and the footer with the keys that apply now. `z` zooms the focused panel over the middle. Overlays
//! (help, the demand form, questions) are drawn last, over the middle of the screen.

use super::app::{App, EStop, FormKind, Overlay, Panel, ADEV_BUFFER_S, ADEV_MIN_SAMPLES, CHANNELS, HELP};
use super::procedure::{FitView, ProcView, RunState, StepState};
use ratatui::buffer::Buffer;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style, Stylize};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{
    Axis, Block, Borders, Cell, Chart, Clear, Dataset, GraphType, LegendPosition, LineGauge, Paragraph, Row, Table,
    Widget, Wrap,
};
use ratectl_drivers::table::{Interlock, Mode, AXIS_NAMES};
use ratectl_procedures::procedure::StepKind;

const CHANNEL_COLORS: [Color; 6] = [
    Color::Red,
    Color::Green,
    Color::Blue,
    Color::Magenta,
    Color::Yellow,
    Color::Cyan,
];

fn panel_block(app: &App, panel: Panel, title: &str) -> Block<'static> {
    let focused = app.focus == panel;
    let style = if focused {
        Style::new().fg(Color::Yellow).add_modifier(Modifier::BOLD)
    } else {
        Style::new()
    };
    let title = if focused {
        format!(" {title} ◀ ")
    } else {
        format!(" {title} ")
    };
    Block::new().borders(Borders::ALL).border_style(style).title(title)
}

impl Widget for &App {
    fn render(self, area: Rect, buf: &mut Buffer) {
        let [title, main, log, status, footer] = Layout::vertical([
            Constraint::Length(1),
            Constraint::Min(10),
            Constraint::Length(7),
            Constraint::Length(1),
            Constraint::Length(1),
        ])
        .areas(area);
        render_title(self, title, buf);
        let (main, log) = if self.zoom && self.focus == Panel::Log {
            (Rect::new(main.x, main.y, main.width, 0), main.union(log))
        } else {
            (main, log)
        };
        if self.zoom && self.focus != Panel::Log {
            render_panel(self, self.focus, main, buf);
        } else {
            let (top, bottom) = match &self.proc {
                Some(_) => {
                    let top_h = if main.height >= 36 { 19 } else { main.height / 2 };
                    let [t, b] = Layout::vertical([Constraint::Length(top_h), Constraint::Fill(1)]).areas(main);
                    (t, Some(b))
                }
                None => (main, None),
            };
            let axes_w = (top.width * 45 / 100).max(top.width.min(56));
            let [axes, imu] = Layout::horizontal([Constraint::Length(axes_w), Constraint::Fill(1)]).areas(top);
            render_axes(self, axes, buf);
            render_imu(self, imu, buf);
            if let Some(b) = bottom {
                let [p, r] = Layout::horizontal([Constraint::Length(axes_w), Constraint::Fill(1)]).areas(b);
                render_procedure(self, p, buf);
                render_results(self, r, buf);
            }
        }
        render_log(self, log, buf);
        let status_text = self.status.clone().unwrap_or_default();
        let status_style = if status_text.starts_with("refused") || status_text.contains("failed") {
            Style::new().fg(Color::Red)
        } else {
            Style::new()
        };
        Paragraph::new(Line::styled(status_text, status_style)).render(status, buf);
        let mut spans = vec![
            Span::styled(" Space ", Style::new().bg(Color::Red).fg(Color::White).bold()),
            Span::raw(" E-STOP  "),
        ];
        for (k, what) in self.context_keys() {
            spans.push(Span::styled(k, Style::new().bold().fg(Color::Cyan)));
            spans.push(Span::raw(format!(" {what}  ")));
        }
        Paragraph::new(Line::from(spans)).render(footer, buf);
        render_overlay(self, area, buf);
    }
}

fn render_panel(app: &App, panel: Panel, area: Rect, buf: &mut Buffer) {
    match panel {
        Panel::Axes => render_axes(app, area, buf),
        Panel::Imu => render_imu(app, area, buf),
        Panel::Procedure => render_procedure(app, area, buf),
        Panel::Results => render_results(app, area, buf),
        Panel::Log => render_log(app, area, buf),
    }
}

fn fmt_duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m{:02}s", s / 3600, s / 60 % 60, s % 60)
    } else {
        format!("{}m{:02}s", s / 60, s % 60)
    }
}

fn run_label(p: &ProcView) -> (String, Style) {
    match &p.run {
        RunState::Ready if p.refused.is_some() => (
            "cannot run on this table: g says why".into(),
            Style::new().fg(Color::Red).bold(),
        ),
        RunState::Ready => ("ready: g starts".into(), Style::new()),
        RunState::Starting => (
            "starting: preparing the table".into(),
            Style::new().fg(Color::Cyan).bold(),
        ),
        RunState::Running => ("RUNNING".into(), Style::new().fg(Color::Cyan).bold()),
        RunState::Pausing => ("PAUSING after this step".into(), Style::new().fg(Color::Yellow).bold()),
        RunState::Paused => ("PAUSED: g resumes".into(), Style::new().fg(Color::Yellow).bold()),
        RunState::Finished => ("FINISHED".into(), Style::new().fg(Color::Green).bold()),
        RunState::Aborted(why) => (format!("ABORTED: {why}"), Style::new().fg(Color::Red).bold()),
        RunState::Failed(why) => (format!("FAILED: {why}"), Style::new().fg(Color::Red).bold()),
    }
}

fn render_procedure(app: &App, area: Rect, buf: &mut Buffer) {
    let Some(p) = &app.proc else { return };
    let block = panel_block(app, Panel::Procedure, &format!("Procedure {}", p.name));
    let inner = block.inner(area);
    block.render(area, buf);
    if inner.height < 3 {
        return;
    }
    let (label, style) = run_label(p);
    let done = p.done();
    let total = p.steps.len();
    let eta = p.eta_s(app.now_s).map_or("—".to_string(), fmt_duration);
    let elapsed = match (p.started_s, p.ended_s) {
        (Some(a), Some(b)) => fmt_duration(b - a),
        (Some(a), None) => fmt_duration(app.now_s - a),
        _ => "—".into(),
    };
    let head = vec![
        Line::styled(label, style),
        Line::raw(format!("{done}/{total} steps done · elapsed {elapsed} · ETA {eta}")),
    ];
    Paragraph::new(head)
        .wrap(Wrap { trim: false })
        .render(Rect::new(inner.x, inner.y, inner.width, 2), buf);
    let ratio = if total == 0 { 0.0 } else { done as f64 / total as f64 };
    LineGauge::default()
        .ratio(ratio.clamp(0.0, 1.0))
        .label(format!("{:3.0}% ", ratio * 100.0))
        .filled_symbol("━")
        .unfilled_symbol("─")
        .filled_style(Style::new().fg(Color::Green))
        .render(Rect::new(inner.x, inner.y + 2, inner.width, 1), buf);
    let mut list = Rect::new(inner.x, inner.y + 3, inner.width, inner.height - 3);
    // Why it cannot run here, whole (the status line holds one row of it), above the steps.
    if let Some(why) = &p.refused {
        let text = format!("refused: {why}");
        let rows = text.chars().count().div_ceil(usize::from(list.width.max(1))) + 1;
        let h = u16::try_from(rows).unwrap_or(u16::MAX).min(list.height);
        Paragraph::new(Line::styled(text, Style::new().fg(Color::Red)))
            .wrap(Wrap { trim: true })
            .render(Rect::new(list.x, list.y, list.width, h), buf);
        list.y += h;
        list.height -= h;
    }
    let n = usize::from(list.height);
    // Keep the current step in view, a few rows from the top.
    let focus = p.current.unwrap_or_else(|| done.min(total.saturating_sub(1)));
    let first = focus.saturating_sub(n / 3).min(total.saturating_sub(n));
    let rows: Vec<Line> = p
        .steps
        .iter()
        .enumerate()
        .skip(first)
        .take(n)
        .map(|(i, s)| {
            let current = p.current == Some(i);
            let state_style = match &s.state {
                StepState::Pending => Style::new().dim(),
                StepState::Moving | StepState::Settling | StepState::Dwelling => Style::new().fg(Color::Cyan).bold(),
                StepState::Done if s.flags > 0 => Style::new().fg(Color::Yellow),
                StepState::Done => Style::new().fg(Color::Green),
                StepState::Flagged(_) | StepState::Remounting => Style::new().fg(Color::Yellow).bold(),
            };
            let kind = match s.kind {
                StepKind::Static => "static",
                StepKind::Rate => "rate",
            };
            let flags = if s.flags > 0 {
                format!(" ⚑{}", s.flags)
            } else {
                String::new()
            };
            let line = Line::from(vec![
                Span::raw(format!("{} {:>3} ", if current { "▶" } else { " " }, i + 1)),
                Span::styled(format!("{:<9}", s.state.label()), state_style),
                Span::raw(format!("{kind:<7}")),
                Span::raw(s.label.clone()),
                Span::styled(flags, Style::new().fg(Color::Yellow)),
            ]);
            if current {
                line.style(Style::new().bg(Color::DarkGray).add_modifier(Modifier::BOLD))
            } else {
                line
            }
        })
        .collect();
    Paragraph::new(rows).render(list, buf);
}

/// Shorter parameter names for the results table.
fn short_name(n: &str) -> String {
    n.replace("accelerometer.", "acc ")
        .replace("gyroscope.", "gyro ")
        .replace("g_sensitivity_dps_per_g", "g_sens_dps/g")
}

fn render_results(app: &App, area: Rect, buf: &mut Buffer) {
    let Some(p) = &app.proc else { return };
    let block = panel_block(app, Panel::Results, "Results");
    let inner = block.inner(area);
    block.render(area, buf);
    let (fit_area, ver_area) = match (&p.verification, inner.width >= 130) {
        (Some(_), true) => {
            let [a, b] = Layout::horizontal([Constraint::Fill(1), Constraint::Length(62)])
                .spacing(3)
                .areas(inner);
            (a, Some(b))
        }
        (Some(_), false) => {
            let h = inner.height.saturating_sub(11);
            let [a, b] = Layout::vertical([Constraint::Length(h), Constraint::Fill(1)]).areas(inner);
            (a, Some(b))
        }
        (None, _) => (inner, None),
    };
    let statics = p.data.iter().filter(|s| s.kind == StepKind::Static).count();
    let summary = format!(
        "fit over {} steps ({statics} static, {} rate)",
        p.data.len(),
        p.data.len() - statics
    );
    match &p.fit {
        FitView::Needs { statics, rates } => {
            let mut need = Vec::new();
            if *statics > 0 {
                need.push(format!("{statics} more static"));
            }
            if *rates > 0 {
                need.push(format!("{rates} more rate"));
            }
            Paragraph::new(vec![
                Line::raw(summary),
                Line::styled(
                    format!("the fit needs {} steps", need.join(" and ")),
                    Style::new().fg(Color::Yellow),
                ),
            ])
            .wrap(Wrap { trim: false })
            .render(fit_area, buf);
        }
        FitView::Failed(why) => {
            Paragraph::new(vec![
                Line::raw(summary),
                Line::styled(format!("no fit yet: {why}"), Style::new().fg(Color::Yellow)),
            ])
            .wrap(Wrap { trim: false })
            .render(fit_area, buf);
        }
        FitView::Fitted(cal) => {
            let truth = p.truth.as_ref().map(|t| t.named_values());
            let sigma = cal.sigma.map(|s| s.as_calibration().named_values());
            let header = match truth {
                Some(_) => Row::new(["parameter", "estimated", "± 1σ", "truth", "error"]),
                None => Row::new(["parameter", "estimated", "± 1σ"]),
            }
            .style(Style::new().bold().fg(Color::Cyan));
            let rows: Vec<Row> = cal
                .named_values()
                .into_iter()
                .enumerate()
                .skip(p.scroll)
                .map(|(i, (name, v))| {
                    let sd = sigma
                        .as_ref()
                        .and_then(|s| s.get(i))
                        .map_or(String::new(), |s| format!("{:>10.6}", s.1));
                    let mut cells = vec![
                        Cell::from(short_name(&name)),
                        Cell::from(format!("{v:>12.6}")),
                        Cell::from(sd),
                    ];
                    if let Some(t) = truth.as_ref().and_then(|t| t.get(i)) {
                        cells.push(Cell::from(format!("{:>12.6}", t.1)));
                        cells.push(Cell::from(format!("{:>11.6}", v - t.1)));
                    }
                    Row::new(cells)
                })
                .collect();
            let widths = [
                Constraint::Min(22),
                Constraint::Length(12),
                Constraint::Length(10),
                Constraint::Length(12),
                Constraint::Length(11),
            ];
            let [sum_area, table_area] = Layout::vertical([Constraint::Length(1), Constraint::Fill(1)]).areas(fit_area);
            let more = if p.scroll > 0 {
                format!(" · from row {} (↑↓)", p.scroll + 1)
            } else {
                String::new()
            };
            Paragraph::new(Line::raw(format!("{summary}{more}")).dim()).render(sum_area, buf);
            Table::new(rows, widths)
                .header(header)
                .column_spacing(1)
                .render(table_area, buf);
        }
    }
    if let (Some(v), Some(area)) = (&p.verification, ver_area) {
        let header = Row::new(["verification", "x", "y", "z"]).style(Style::new().bold().fg(Color::Cyan));
        let g = &v.gyroscope;
        let a = &v.accelerometer;
        let row = |name: &str, x: [f64; 3]| {
            Row::new([
                Cell::from(name.to_string()),
                Cell::from(format!("{:>9.4}", x[0])),
                Cell::from(format!("{:>9.4}", x[1])),
                Cell::from(format!("{:>9.4}", x[2])),
            ])
        };
        let rows = vec![
            row("gyro RMS before (deg/h)", g.before.rms_dph),
            row("gyro RMS after (deg/h)", g.after.rms_dph),
            row("gyro repeat. before (deg/h)", g.before.repeatability_dph),
            row("gyro repeat. after (deg/h)", g.after.repeatability_dph),
            row("accel RMS before (mg)", a.before.rms_mg),
            row("accel RMS after (mg)", a.after.rms_mg),
            row("accel repeat. before (mg)", a.before.repeatability_mg),
            row("accel repeat. after (mg)", a.after.repeatability_mg),
        ];
        let [t, foot] = Layout::vertical([Constraint::Length(10), Constraint::Fill(1)]).areas(area);
        Table::new(
            rows,
            [
                Constraint::Min(28),
                Constraint::Length(9),
                Constraint::Length(9),
                Constraint::Length(9),
            ],
        )
        .header(header)
        .column_spacing(1)
        .render(t, buf);
        let mut lines = vec![Line::raw(format!(
            "over {} steps, {} samples (output − reference)",
            v.steps, v.samples
        ))
        .dim()];
        if let Some(r) = &p.recording {
            lines.push(Line::raw(format!("recording: {r}")).dim());
        }
        Paragraph::new(lines).wrap(Wrap { trim: false }).render(foot, buf);
    }
}

fn render_title(app: &App, area: Rect, buf: &mut Buffer) {
    let estop = match app.estop {
        EStop::Idle => String::new(),
        EStop::Requested => "  E-STOP REQUESTED".into(),
        EStop::Braking { latency_ms } => format!("  E-STOP: braking (sent in {latency_ms:.1} ms)"),
        EStop::AtRest { .. } => "  E-STOP: at rest, interlocks open".into(),
        EStop::Failed => "  E-STOP FAILED".into(),
    };
    let moving = if app.moving() { "  MOVING" } else { "" };
    let pending = if app.pending > 0 {
        format!("  {} pending", app.pending)
    } else {
        String::new()
    };
    let line = Line::from(vec![
        Span::styled(" [Space] E-STOP ", Style::new().bg(Color::Red).fg(Color::White).bold()),
        Span::raw(format!(" ratectl tui · table {}", app.table_name)),
        Span::styled(moving, Style::new().fg(Color::Yellow).bold()),
        Span::styled(estop, Style::new().fg(Color::Red).bold()),
        Span::raw(pending),
        Span::raw("   ? help"),
    ]);
    Paragraph::new(line).render(area, buf);
}

fn render_axes(app: &App, area: Rect, buf: &mut Buffer) {
    let block = panel_block(app, Panel::Axes, "Axes");
    let inner = block.inner(area);
    block.render(area, buf);
    let mut lines: Vec<Line> = Vec::new();
    if let Some(e) = &app.link_error {
        lines.push(Line::styled(
            format!("TABLE LINK: {e}"),
            Style::new().fg(Color::Red).bold(),
        ));
    }
    let Some(axes) = app.axes else {
        lines.push(Line::raw("waiting for the table state…"));
        Paragraph::new(lines).wrap(Wrap { trim: false }).render(inner, buf);
        return;
    };
    let width = usize::from(inner.width.max(1));
    let header_rows: usize = lines.iter().map(|l| l.width().max(1).div_ceil(width)).sum();
    let header_rows = u16::try_from(header_rows).unwrap_or(u16::MAX);
    Paragraph::new(lines).wrap(Wrap { trim: false }).render(inner, buf);
    let mut y = inner.y.saturating_add(header_rows);
    for (i, st) in axes.iter().enumerate() {
        if y.saturating_add(4) > inner.bottom() {
            break;
        }
        let axis = i as u8 + 1;
        let selected = app.axis == axis;
        let marker = if selected { "▶" } else { " " };
        let il_style = match st.interlock {
            Interlock::Close => Style::new().fg(Color::Green).bold(),
            Interlock::Open => Style::new(),
            Interlock::Fault => Style::new().fg(Color::White).bg(Color::Red).bold(),
        };
        let mode_style = match st.mode {
            Mode::Off => Style::new(),
            _ => Style::new().fg(Color::Cyan).bold(),
        };
        let name_style = if selected {
            Style::new().bold().fg(Color::Yellow)
        } else {
            Style::new().bold()
        };
        let l = &app.limits;
        let rows = [
            Line::from(vec![
                Span::styled(format!("{marker} {axis} {:<7}", AXIS_NAMES[i]), name_style),
                Span::raw(" mode "),
                Span::styled(format!("{:<9}", st.mode.to_string()), mode_style),
                Span::raw("interlock "),
                Span::styled(st.interlock.to_string(), il_style),
            ]),
            Line::raw(format!(
                "  pos {:+9.3}°  rate {:+8.3}°/s  acc {:+7.2}°/s²",
                st.position_deg, st.rate_dps, st.accel_dps2
            )),
            Line::raw(format!(
                "  limits: rate ±{} °/s · move {} °/s, {} °/s²",
                l.rate_dps[i], l.position_rate_dps[i], l.position_accel_dps2[i]
            ))
            .dim(),
        ];
        for (k, row) in rows.into_iter().enumerate() {
            let r = Rect::new(inner.x, y + k as u16, inner.width, 1);
            Paragraph::new(row).render(r, buf);
        }
        let turn = st.position_deg.rem_euclid(360.0);
        LineGauge::default()
            .ratio((turn / 360.0).clamp(0.0, 1.0))
            .label(format!("  {turn:6.1}°/360 "))
            .filled_symbol("━")
            .unfilled_symbol("─")
            .filled_style(Style::new().fg(Color::Cyan))
            .render(Rect::new(inner.x, y + 3, inner.width.min(60), 1), buf);
        y += 5;
    }
    if y < inner.bottom() {
        let mut lines = vec![Line::raw("faults:").bold()];
        if app.faults.is_empty() && !axes.iter().any(|a| a.interlock == Interlock::Fault) {
            lines[0] = Line::raw("faults: none");
        }
        for (i, st) in axes.iter().enumerate() {
            if st.interlock == Interlock::Fault {
                lines.push(Line::styled(
                    format!("  axis {} fault latched: c clears", i + 1),
                    Style::new().fg(Color::Red),
                ));
            }
        }
        for f in &app.faults {
            lines.push(Line::styled(format!("  {f}"), Style::new().fg(Color::Red)));
        }
        Paragraph::new(lines).render(Rect::new(inner.x, y, inner.width, inner.bottom() - y), buf);
    }
}

fn render_imu(app: &App, area: Rect, buf: &mut Buffer) {
    if app.adev.shown {
        return render_adev(app, area, buf);
    }
    let block = panel_block(app, Panel::Imu, "IMU");
    let inner = block.inner(area);
    block.render(area, buf);
    let imu = &app.imu;
    let mut lines = Vec::new();
    if let Some(why) = &imu.failed {
        lines.push(Line::styled(
            format!("IMU STREAM LOST: {why}"),
            Style::new().fg(Color::Red).bold(),
        ));
    }
    // The readouts: the latest batch mean, raw, and compensated when a calibration is in use.
    let readouts = |gyro_dps: [f64; 3], accel_g: [f64; 3], lines: &mut Vec<Line>| {
        let mut gyro = vec![Span::raw("gyro  ")];
        let mut acc = vec![Span::raw("accel ")];
        for k in 0..3 {
            gyro.push(Span::styled(
                format!("{} {:+9.4} ", CHANNELS[k], gyro_dps[k]),
                Style::new().fg(CHANNEL_COLORS[k]),
            ));
            acc.push(Span::styled(
                format!("{} {:+9.5} ", CHANNELS[k + 3], accel_g[k]),
                Style::new().fg(CHANNEL_COLORS[k + 3]),
            ));
        }
        gyro.push(Span::raw("°/s"));
        acc.push(Span::raw("g"));
        lines.push(Line::from(gyro));
        lines.push(Line::from(acc));
    };
    match &imu.mean {
        Some(m) => readouts([m[0], m[1], m[2]], [m[3], m[4], m[5]], &mut lines),
        None => lines.push(Line::raw("waiting for IMU samples…")),
    }
    if let Some(c) = &app.calibration {
        lines.push(Line::styled(
            format!("calibrated (eq. 5.17/5.18) with {}:", c.source),
            Style::new().fg(Color::Green).bold(),
        ));
        if let Some(c) = app.calibrated() {
            readouts(c.gyro_dps, c.accel_g, &mut lines);
        }
    }
    let rate = imu.sample_rate_hz.map_or("—".to_string(), |r| format!("{r:.0} Hz"));
    let st = &imu.stats;
    let err_style = if st.crc_errors > 0 || st.samples_missing > 0 {
        Style::new().fg(Color::Red)
    } else {
        Style::new()
    };
    lines.push(Line::raw(format!("sample rate {rate} · frames {}", st.frames)));
    lines.push(Line::styled(
        format!(
            "CRC errors {} · dropped frames {} ({} gaps) · bytes skipped {}",
            st.crc_errors, st.samples_missing, st.gaps, st.bytes_dropped
        ),
        err_style,
    ));
    let shown: Vec<String> = CHANNELS
        .iter()
        .zip(imu.shown)
        .map(|(n, on)| if on { n.to_string() } else { "·".repeat(n.len()) })
        .collect();
    lines.push(Line::raw(format!("chart: last {} s of {}", imu.window_s, shown.join(" "))).dim());
    let head = lines.len() as u16;
    Paragraph::new(lines).render(inner, buf);
    if inner.height <= head + 3 {
        return;
    }
    let chart_area = Rect::new(inner.x, inner.y + head, inner.width, inner.height - head);
    let now = imu.history.back().map_or(0.0, |p| p.t_s);
    let t0 = now - imu.window_s;
    let series: Vec<(usize, Vec<(f64, f64)>)> = (0..6)
        .filter(|&k| imu.shown[k])
        .map(|k| {
            let pts = imu
                .history
                .iter()
                .filter(|p| p.t_s >= t0)
                .map(|p| (p.t_s - now, p.values[k]))
                .collect();
            (k, pts)
        })
        .collect();
    let (mut lo, mut hi) = series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|&(_, v)| v))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !(lo.is_finite() && hi.is_finite()) {
        (lo, hi) = (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.1).max(1e-3);
    let (lo, hi) = (lo - pad, hi + pad);
    let datasets = series
        .iter()
        .map(|(k, pts)| {
            Dataset::default()
                .name(CHANNELS[*k])
                .marker(Marker::Braille)
                .graph_type(GraphType::Line)
                .style(Style::new().fg(CHANNEL_COLORS[*k]))
                .data(pts)
        })
        .collect();
    Chart::new(datasets)
        .x_axis(
            Axis::default()
                .bounds([-imu.window_s, 0.0])
                .labels([format!("-{} s", imu.window_s), "now".to_string()]),
        )
        .y_axis(
            Axis::default()
                .bounds([lo, hi])
                .labels([format!("{lo:.3}"), format!("{hi:.3}")]),
        )
        .render(chart_area, buf);
}

/// `10^k` as a τ or deviation label: `0.01`, `1`, `100` within ±3 decades, else `1e-5`.
fn decade_label(k: i32) -> String {
    if (-3..=3).contains(&k) {
        format!("{}", 10f64.powi(k))
    } else {
        format!("1e{k}")
    }
}

/// The IMU panel's Allan deviation view: the state of the static record, then the overlapping ADEV of the
/// gyros and of the accelerometers, log10 τ against log10 ADEV.
fn render_adev(app: &App, area: Rect, buf: &mut Buffer) {
    let block = panel_block(app, Panel::Imu, "IMU · Allan deviation");
    let inner = block.inner(area);
    block.render(area, buf);
    let v = &app.adev;
    let kept = v.samples();
    let mut lines = vec![Line::raw(format!(
        "static record {} of {} · {kept} samples at {} Hz",
        fmt_duration(kept as f64 / v.rate_hz),
        fmt_duration(ADEV_BUFFER_S),
        v.rate_hz
    ))];
    if let Some(why) = &v.reset_reason {
        lines.push(Line::styled(
            format!("cleared: {why} (ADEV needs static data)"),
            Style::new().fg(Color::Yellow),
        ));
    }
    if let Some(e) = &v.error {
        lines.push(Line::styled(format!("ADEV failed: {e}"), Style::new().fg(Color::Red)));
    }
    match &v.curves {
        Some((_, n)) => lines.push(Line::raw(format!("overlapping ADEV, octave τ, of the latest {n} samples")).dim()),
        None if kept < ADEV_MIN_SAMPLES => lines.push(Line::raw(format!(
            "waiting for {ADEV_MIN_SAMPLES} samples at rest: {kept} so far"
        ))),
        None => lines.push(Line::raw("computing…")),
    }
    let head = lines.len() as u16;
    Paragraph::new(lines).render(inner, buf);
    if inner.height <= head + 4 {
        return;
    }
    let charts = Rect::new(inner.x, inner.y + head, inner.width, inner.height - head);
    let [gyro, accel] = if charts.width >= 2 * charts.height.max(30) {
        Layout::horizontal([Constraint::Fill(1); 2]).spacing(2).areas(charts)
    } else {
        Layout::vertical([Constraint::Fill(1); 2]).areas(charts)
    };
    let curves = v.curves.as_ref().map(|(c, _)| c.as_slice()).unwrap_or_default();
    render_adev_chart(curves, 0..3, "gyro", "°/s", gyro, buf);
    render_adev_chart(curves, 3..6, "accel", "g", accel, buf);
}

fn render_adev_chart(
    curves: &[ratectl_procedures::noise::allan::AllanCurve],
    channels: std::ops::Range<usize>,
    what: &str,
    unit: &str,
    area: Rect,
    buf: &mut Buffer,
) {
    let series: Vec<(usize, Vec<(f64, f64)>)> = channels
        .filter_map(|k| {
            let pts: Vec<(f64, f64)> = curves
                .get(k)?
                .points
                .iter()
                .filter(|p| p.dev > 0.0)
                .map(|p| (p.tau_s.log10(), p.dev.log10()))
                .collect();
            Some((k, pts))
        })
        .collect();
    let range = |f: fn(&(f64, f64)) -> f64| {
        let (lo, hi) = series
            .iter()
            .flat_map(|(_, p)| p.iter().map(f))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        if lo.is_finite() && hi.is_finite() {
            let (lo, hi) = (lo.floor() as i32, hi.ceil() as i32);
            (lo, hi.max(lo + 1))
        } else {
            (-3, 0)
        }
    };
    let (x0, x1) = range(|p| p.0);
    let (y0, y1) = range(|p| p.1);
    let datasets = series
        .iter()
        .map(|(k, pts)| {
            Dataset::default()
                .name(CHANNELS[*k])
                .marker(Marker::Braille)
                .graph_type(GraphType::Line)
                .style(Style::new().fg(CHANNEL_COLORS[*k]))
                .data(pts)
        })
        .collect();
    Chart::new(datasets)
        .block(Block::new().title(format!(" {what} ADEV ({unit}) ")))
        .x_axis(
            Axis::default()
                .title("τ s")
                .bounds([f64::from(x0), f64::from(x1)])
                .labels((x0..=x1).map(decade_label)),
        )
        .y_axis(
            Axis::default()
                .bounds([f64::from(y0), f64::from(y1)])
                .labels((y0..=y1).map(decade_label)),
        )
        .legend_position(Some(LegendPosition::TopRight))
        .hidden_legend_constraints((Constraint::Ratio(1, 2), Constraint::Ratio(1, 2)))
        .render(area, buf);
}

fn render_log(app: &App, area: Rect, buf: &mut Buffer) {
    let block = panel_block(app, Panel::Log, "Log");
    let inner = block.inner(area);
    block.render(area, buf);
    let n = usize::from(inner.height);
    let lines: Vec<Line> = app
        .log
        .iter()
        .skip(app.log.len().saturating_sub(n))
        .map(|l| {
            let style = if l.contains("ERROR") {
                Style::new().fg(Color::Red)
            } else if l.contains("WARN") {
                Style::new().fg(Color::Yellow)
            } else {
                Style::new()
            };
            Line::styled(l.clone(), style)
        })
        .collect();
    Paragraph::new(lines).render(inner, buf);
}

fn centered(area: Rect, width: u16, height: u16) -> Rect {
    let w = width.min(area.width);
    let h = height.min(area.height);
    Rect::new(area.x + (area.width - w) / 2, area.y + (area.height - h) / 2, w, h)
}

/// The re-mount panel: what the operator must do, and why the last confirmation was refused.
fn remount_panel(p: &crate::engine::operator::Prompt) -> (String, Vec<Line<'static>>) {
    let mut lines = Vec::new();
    if let Some(why) = &p.refused {
        lines.push(Line::styled(
            format!("Refused: {why}. Mount it again:"),
            Style::new().fg(Color::Red).bold(),
        ));
    }
    let mut instruction = p.instruction.clone();
    if let Some(first) = instruction.get(..1) {
        instruction.replace_range(..1, &first.to_uppercase());
    }
    lines.push(Line::raw(format!("{instruction}.")).bold());
    lines.push(Line::raw(
        "The table is at rest at 0° with its servo off; the mount is checked against gravity.",
    ));
    lines.push(Line::raw("Enter: done · a: abort the run · Space: E-stop").fg(Color::Cyan));
    (format!("Re-mount the IMU (step {})", p.step), lines)
}

fn render_overlay(app: &App, area: Rect, buf: &mut Buffer) {
    let remount_title;
    let (title, lines, width): (&str, Vec<Line>, u16) = match &app.overlay {
        Overlay::None => match &app.remount {
            Some(p) => {
                let (t, lines) = remount_panel(p);
                remount_title = t;
                (remount_title.as_str(), lines, 120)
            }
            None => return,
        },
        Overlay::Help => {
            let lines = HELP
                .iter()
                .map(|(k, what)| {
                    Line::from(vec![
                        Span::styled(format!("{k:>16}  "), Style::new().bold().fg(Color::Cyan)),
                        Span::raw(*what),
                    ])
                })
                .collect();
            ("Keys (? or Esc closes)", lines, 100)
        }
        Overlay::Form(f) => {
            let i = usize::from(f.axis) - 1;
            let (what, unit, limit) = match f.kind {
                FormKind::Rate => (
                    "Rate demand",
                    "deg/s",
                    format!("limit ±{} deg/s", app.limits.rate_dps[i]),
                ),
                FormKind::Position => (
                    "Position demand",
                    "deg",
                    format!("within ±{}°", super::app::MAX_POSITION_DEG),
                ),
            };
            let mut lines = vec![
                Line::raw(format!("{what}, axis {} ({}), {unit}; {limit}", f.axis, AXIS_NAMES[i])),
                Line::from(vec![
                    Span::raw("> "),
                    Span::styled(format!("{}_", f.input), Style::new().bold()),
                ]),
            ];
            match &f.error {
                Some(e) => lines.push(Line::styled(
                    format!("refused: {e}"),
                    Style::new().fg(Color::Red).bold(),
                )),
                None => lines.push(Line::raw("Enter checks the value, then asks before sending · Esc cancels").dim()),
            }
            ("Demand", lines, 90)
        }
        Overlay::Confirm { question, .. } => (
            "Confirm motion",
            vec![Line::raw(question.clone()).bold(), Line::raw("y: send · n/Esc: cancel")],
            90,
        ),
        Overlay::ConfirmStart(q) => (
            "Start procedure",
            vec![
                Line::raw(q.clone()).bold(),
                Line::raw("y: start · n/Esc: cancel · Space stops it at any time"),
            ],
            90,
        ),
        Overlay::ConfirmQuit => (
            "Quit",
            vec![
                Line::raw(if app.procedure_active() {
                    "A procedure runs. Stop it and every axis (E-stop) and quit?"
                } else {
                    "The table is moving. Stop every axis (E-stop) and quit?"
                })
                .bold(),
                Line::raw("y: stop and quit · n: stay"),
            ],
            70,
        ),
    };
    // Long lines wrap: each takes the rows its width needs, and one more for what word wrapping loses.
    let inner_w = usize::from(width.min(area.width).saturating_sub(2)).max(1);
    let rows: usize = lines
        .iter()
        .map(|l| match l.width() {
            w if w <= inner_w => 1,
            w => w.div_ceil(inner_w) + 1,
        })
        .sum();
    let height = u16::try_from(rows).unwrap_or(u16::MAX).saturating_add(2);
    let r = centered(area, width, height);
    Clear.render(r, buf);
    Paragraph::new(lines)
        .wrap(Wrap { trim: false })
        .block(
            Block::new()
                .borders(Borders::ALL)
                .border_style(Style::new().fg(Color::Yellow))
                .title(format!(" {title} ")),
        )
        .render(r, buf);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tui::app::tests::{app, axis, ch, idle};
    use crate::tui::app::TableEvent;
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;
    use ratectl_drivers::bridge::{BridgeStats, ImuSample};

    /// Renders `app` on a `TestBackend` and returns the screen as text lines.
    fn screen(app: &App, width: u16, height: u16) -> Vec<String> {
        let mut t = Terminal::new(TestBackend::new(width, height)).unwrap();
        t.draw(|f| f.render_widget(app, f.area())).unwrap();
        let buf = t.backend().buffer();
        (0..height)
            .map(|y| {
                (0..width)
                    .map(|x| buf[(x, y)].symbol())
                    .collect::<String>()
                    .trim_end()
                    .to_string()
            })
            .collect()
    }

    fn find<'a>(lines: &'a [String], needle: &str) -> &'a str {
        lines
            .iter()
            .find(|l| l.contains(needle))
            .unwrap_or_else(|| panic!("{needle:?} is not on screen:\n{}", lines.join("\n")))
    }

    fn squash(s: &str) -> String {
        s.split_whitespace().collect::<Vec<_>>().join(" ")
    }

    /// The text of the panel cell (between `│` borders) of the line holding `needle`, squashed.
    fn seg(lines: &[String], needle: &str) -> String {
        let l = find(lines, needle);
        squash(l.split('│').find(|c| c.contains(needle)).unwrap_or(l))
    }

    #[test]
    fn idle_screen() {
        let a = app();
        let s = screen(&a, 120, 40);
        assert!(s[0].starts_with(" [Space] E-STOP  ratectl tui · table sim"), "{}", s[0]);
        assert!(!s[0].contains("MOVING"));
        assert!(squash(find(&s, "1 inner")).contains("▶ 1 inner mode Off interlock Open"));
        assert!(squash(find(&s, "2 middle")).contains("2 middle mode Off interlock Open"));
        assert_eq!(
            s.iter()
                .filter(|l| squash(l).contains("pos +0.000° rate +0.000°/s acc +0.00°/s²"))
                .count(),
            3
        );
        assert!(find(&s, "limits:").contains("limits: rate ±300 °/s · move 100 °/s, 100 °/s²"));
        find(&s, "faults: none");
        find(&s, "waiting for IMU samples…");
        let footer = &s[39];
        assert!(footer.starts_with(" Space  E-STOP"), "{footer}");
        for k in ["s servo", "r rate", "p position", "Tab panel", "? help", "q quit"] {
            assert!(footer.contains(k), "{k} missing from the footer: {footer}");
        }
    }

    #[test]
    fn servoed_and_moving_screen() {
        let mut a = app();
        let mut st = idle();
        st[0] = axis(Mode::Rate, Interlock::Close, 90.0, 10.0);
        a.on_table(TableEvent::State(st));
        let sample = ImuSample {
            counter: 5,
            gyro_dps: [11.25, 1.5, -1.75],
            accel_g: [0.25, 0.5, 1.0],
            temp_c: 25.0,
            diag: 0,
            mag_ut: None,
        };
        let stats = BridgeStats {
            frames: 1234,
            crc_errors: 2,
            bytes_dropped: 70,
            gaps: 1,
            samples_missing: 3,
            ..Default::default()
        };
        a.on_imu(&[sample], stats, 0.0);
        a.on_imu(
            &[ImuSample {
                counter: 1005,
                ..sample
            }],
            stats,
            1.0,
        );
        let s = screen(&a, 120, 40);
        assert!(s[0].contains("MOVING"), "{}", s[0]);
        assert!(squash(find(&s, "1 inner")).contains("▶ 1 inner mode Rate interlock Close"));
        assert!(squash(find(&s, "+90.000°")).contains("pos +90.000° rate +10.000°/s acc +0.00°/s²"));
        let gauge = find(&s, "90.0°/360");
        let (filled, empty) = (gauge.matches('━').count(), gauge.matches('─').count());
        assert!(
            filled > 0 && (filled * 4).abs_diff(filled + empty) <= 4,
            "a quarter full: {gauge}"
        );
        assert!(squash(find(&s, "gyro")).contains("gyro gx +11.2500 gy +1.5000 gz -1.7500 °/s"));
        assert!(squash(find(&s, "accel ax")).contains("accel ax +0.25000 ay +0.50000 az +1.00000 g"));
        find(&s, "sample rate 1000 Hz · frames 1234");
        find(&s, "CRC errors 2 · dropped frames 3 (1 gaps) · bytes skipped 70");
        find(&s, "chart: last 10 s of gx gy gz");
    }

    #[test]
    fn error_state_screen() {
        let mut a = app();
        let mut st = idle();
        st[1].interlock = Interlock::Fault;
        a.on_table(TableEvent::State(st));
        a.on_table(TableEvent::LinkError(
            "timeout: no reply to `:R:V? 1` within 1 s".into(),
        ));
        a.on_table(TableEvent::TableError {
            code: 202,
            text: "fault latched on axis 2".into(),
        });
        a.on_table(TableEvent::Failed {
            what: "rate 5 deg/s on axis 2".into(),
            error: "ERR 202".into(),
        });
        a.on_imu_failed("disconnected".into());
        let s = screen(&a, 120, 40);
        find(&s, "TABLE LINK: timeout: no reply to `:R:V? 1` within 1 s");
        assert!(squash(find(&s, "2 middle")).contains("interlock Fault"));
        find(&s, "axis 2 fault latched: c clears");
        find(&s, "table error 202: fault latched on axis 2");
        find(&s, "IMU STREAM LOST: disconnected");
        assert_eq!(s[38], "rate 5 deg/s on axis 2 failed: ERR 202");
    }

    #[test]
    fn help_overlay_lists_every_key() {
        let mut a = app();
        a.on_key(ch('?'));
        let s = screen(&a, 120, 40);
        find(&s, "Keys (? or Esc closes)");
        for (k, what) in HELP {
            let line = find(&s, what);
            assert!(line.contains(k), "{k} {what}: {line}");
        }
        assert!(s[39].contains("?/Esc close help"), "{}", s[39]);
        assert!(s[0].contains("[Space] E-STOP"), "the E-stop key stays on screen");
    }

    #[test]
    fn a_refused_demand_shows_its_reason() {
        let mut a = app();
        let mut st = idle();
        st[0] = axis(Mode::Rate, Interlock::Close, 0.0, 0.0);
        a.on_table(TableEvent::State(st));
        for c in "r400".chars() {
            a.on_key(ch(c));
        }
        assert!(a
            .on_key(crate::tui::app::tests::key(ratatui::crossterm::event::KeyCode::Enter))
            .is_empty());
        let s = screen(&a, 120, 40);
        find(&s, "Rate demand, axis 1 (inner), deg/s; limit ±300 deg/s");
        find(&s, "> 400_");
        find(
            &s,
            "refused: rate 400 deg/s on axis 1 exceeds the configured limit ±300 deg/s",
        );
    }

    #[test]
    fn a_small_terminal_does_not_panic() {
        let mut a = app();
        a.on_key(ch('?'));
        for (w, h) in [(20, 5), (1, 1), (80, 24), (0, 0)] {
            screen(&a, w, h);
        }
    }

    #[test]
    fn procedure_running_screen() {
        use crate::engine::sequencer::{SeqEvent, StepPhase};
        use crate::tui::app::tests::{proc_app, step_data, twelve_steps};
        let p = twelve_steps();
        let truth = ratectl_procedures::model::Calibration::thesis_table6();
        let mut a = proc_app();
        a.on_key(ch('g'));
        a.on_key(ch('y'));
        a.tick(100.0);
        a.on_seq(SeqEvent::Started);
        for i in 0..3 {
            a.on_seq(SeqEvent::StepStarted(i));
            if i == 1 {
                a.on_seq(SeqEvent::Flagged(1, "the table left the target".into()));
            }
            a.on_seq(SeqEvent::StepDone(i, step_data(&p, i, &truth)));
        }
        a.on_seq(SeqEvent::StepStarted(3));
        a.on_seq(SeqEvent::Phase(3, StepPhase::Settling));
        a.tick(106.0);
        let mut st = idle();
        st[0] = axis(Mode::Position, Interlock::Close, 90.0, 3.0);
        a.on_table(TableEvent::State(st));
        a.on_key(ch('r'));
        let s = screen(&a, 160, 48);
        find(&s, "Procedure twelve ◀");
        find(&s, "RUNNING");
        find(&s, "3/12 steps done · elapsed 0m06s · ETA 0m18s");
        find(&s, " 25% ");
        for (n, state, kind) in [(1, "done", "static"), (3, "done", "static"), (4, "settling", "static")] {
            let l = squash(find(&s, &format!("step {n} ")));
            assert!(l.contains(&format!("{n} {state} {kind} step {n}")), "{l}");
        }
        assert!(
            squash(find(&s, "step 2 ")).contains("2 done static step 2 ⚑1"),
            "flagged once"
        );
        assert!(squash(find(&s, "step 12")).contains("12 pending rate step 12"));
        // The current step is marked and highlighted.
        let row = s.iter().position(|l| l.contains("step 4 ")).unwrap();
        assert!(s[row].contains("▶   4 settling"), "{}", s[row]);
        let x = s[row].find("▶").unwrap();
        let buf_row = u16::try_from(row).unwrap();
        let mut t = ratatui::Terminal::new(TestBackend::new(160, 48)).unwrap();
        t.draw(|f| f.render_widget(&a, f.area())).unwrap();
        let cell = &t.backend().buffer()[(u16::try_from(s[row][..x].chars().count()).unwrap(), buf_row)];
        assert_eq!(cell.bg, Color::DarkGray, "the current step is highlighted");
        // Results so far: what the fit still needs.
        find(&s, "fit over 3 steps (3 static, 0 rate)");
        find(&s, "the fit needs 1 more static and 5 more rate steps");
        // Manual commands are refused with the reason, the E-stop is on screen, the footer is in context.
        assert_eq!(
            s[46],
            "refused: the procedure drives the table (h pauses, a or Space aborts it)"
        );
        assert!(s[0].contains("[Space] E-STOP"));
        assert!(s[47].contains("h pause") && s[47].contains("a abort"), "{}", s[47]);
    }

    #[test]
    fn the_remount_panel_shows_the_instruction_and_the_refusal() {
        use crate::tui::app::tests::{app_waiting_for_a_remount, remount_prompt};
        let mut a = app_waiting_for_a_remount();
        let s = screen(&a, 160, 48);
        find(&s, "Re-mount the IMU (step 4)");
        find(
            &s,
            "Turn the cube so that the IMU's +x axis points up and its -z axis towards the platter's 0° mark.",
        );
        find(
            &s,
            "The table is at rest at 0° with its servo off; the mount is checked against gravity.",
        );
        find(&s, "Enter: done · a: abort the run · Space: E-stop");
        assert!(!s.iter().any(|l| l.contains("Refused")), "{}", s.join("\n"));
        assert!(squash(find(&s, "step 4 ")).contains("4 re-mount static step 4"));
        assert!(
            s[47].contains("Enter re-mounted: check it") && s[47].contains("a abort the run"),
            "{}",
            s[47]
        );
        assert!(s[0].contains("[Space] E-STOP"));
        a.on_key(ratatui::crossterm::event::KeyEvent::new(
            ratatui::crossterm::event::KeyCode::Enter,
            ratatui::crossterm::event::KeyModifiers::NONE,
        ));
        assert!(!screen(&a, 160, 48).iter().any(|l| l.contains("Re-mount the IMU")));
        a.on_prompt(remount_prompt(Some(
            "+y is up, expected +x (90.0° from the expected direction, more than 1°)",
        )));
        let s = screen(&a, 160, 48);
        find(
            &s,
            "Refused: +y is up, expected +x (90.0° from the expected direction, more than 1°). Mount it again:",
        );
        find(&s, "Turn the cube so that the IMU's +x axis points up");
        // On a narrow terminal the lines wrap inside the panel: the last one is still there.
        let s = screen(&a, 80, 40);
        find(&s, "Enter: done · a: abort the run · Space: E-stop");
    }

    #[test]
    fn a_procedure_this_table_cannot_run_shows_why_in_its_panel() {
        use crate::tui::app::tests::proc_app;
        let why = "procedure 'six-position' on this 1-axis table re-mounts the IMU by hand 5 time(s), first before \
                   step 4: describe the cube fixture in the station configuration's [cube] (squareness_arcsec at \
                   least; see docs/src/hardware/serial-tcp-spi.md)";
        let mut a = proc_app();
        a.proc = a.proc.map(|p| p.with_refusal(Some(why.into())));
        let s = screen(&a, 160, 48);
        find(&s, "cannot run on this table: g says why");
        // The whole reason, wrapped in the procedure panel: the [cube] section is named.
        let panel: String = s
            .iter()
            .filter_map(|l| l.split('│').nth(1))
            .map(str::trim)
            .collect::<Vec<_>>()
            .join(" ");
        assert!(
            panel.contains("refused: procedure 'six-position' on this 1-axis table"),
            "{panel}"
        );
        assert!(panel.contains("[cube] (squareness_arcsec at least;"), "{panel}");
        find(&s, "step 1 ");
    }

    #[test]
    fn results_screen() {
        use crate::engine::sequencer::SeqEvent;
        use crate::tui::app::tests::{proc_app, step_data, twelve_steps};
        let p = twelve_steps();
        let truth = ratectl_procedures::model::Calibration::thesis_table6();
        let mut a = proc_app();
        a.on_key(ch('g'));
        a.on_key(ch('y'));
        a.on_seq(SeqEvent::Started);
        // The estimate: the truth with the accelerometer x bias off by 0.5 mg.
        let mut est = truth;
        est.accelerometer.bias_mg[0] += 0.5;
        for i in 0..12 {
            a.on_seq(SeqEvent::StepStarted(i));
            a.on_seq(SeqEvent::StepDone(i, step_data(&p, i, &est)));
        }
        a.on_proc_finished(Ok(()), Some("/tmp/r.mcap (closed, readable)".into()));
        a.on_key(ch('z'));
        let s = screen(&a, 160, 48);
        find(&s, "Results ◀");
        find(&s, "fit over 12 steps (6 static, 6 rate)");
        assert!(squash(find(&s, "parameter")).contains("parameter estimated ± 1σ truth error"));
        let bias = seg(&s, "acc bias_mg.x");
        let cols: Vec<&str> = bias.split(' ').skip(2).take(4).collect();
        assert_eq!(cols[0], format!("{:.6}", est.accelerometer.bias_mg[0]), "{bias}");
        let sd: f64 = cols[1].parse().unwrap_or_else(|_| panic!("no σ in {bias}"));
        assert!(sd.is_finite() && sd >= 0.0, "{bias}");
        assert_eq!(
            cols[2..],
            [format!("{:.6}", truth.accelerometer.bias_mg[0]), "0.500000".to_string()],
            "{bias}"
        );
        let names = truth.named_values();
        assert_eq!(names.len(), 27, "every parameter fits on the zoomed screen");
        for (n, v) in &names[1..] {
            let row = seg(&s, &format!("{} ", short_name(n)));
            // The name's words, then estimated, σ, truth and error (the verification may follow on the right).
            let words = short_name(n).split_whitespace().count();
            let cols: Vec<&str> = row.split(' ').skip(words).take(4).collect();
            assert_eq!([cols[0], cols[2]], [format!("{v:.6}"), format!("{v:.6}")], "{n}: {row}");
            assert!(cols[1].parse::<f64>().is_ok(), "{n}: {row}");
            assert!(cols[3] == "0.000000" || cols[3] == "-0.000000", "{n}: {row}");
        }
        assert!(squash(find(&s, "verification")).contains("verification x y z"));
        let ver = a.proc.as_ref().unwrap().verification.unwrap();
        let row = seg(&s, "accel RMS before (mg)");
        let want = format!(
            "accel RMS before (mg) {:.4} {:.4} {:.4}",
            ver.accelerometer.before.rms_mg[0], ver.accelerometer.before.rms_mg[1], ver.accelerometer.before.rms_mg[2]
        );
        assert!(row.ends_with(&want), "{row} vs {want}");
        for r in [
            "gyro RMS before (deg/h)",
            "gyro RMS after (deg/h)",
            "gyro repeat. before (deg/h)",
            "gyro repeat. after (deg/h)",
            "accel RMS after (mg)",
            "accel repeat. before (mg)",
            "accel repeat. after (mg)",
        ] {
            find(&s, r);
        }
        find(&s, "over 12 steps, 120 samples (output − reference)");
        find(&s, "recording: /tmp/r.mcap (closed, readable)");
        assert_eq!(s[46], "procedure twelve finished: every step done, the table at rest");
        // Unzoomed, every panel is back and the procedure shows it finished.
        a.on_key(ch('z'));
        let s = screen(&a, 160, 48);
        find(&s, "FINISHED");
        find(&s, "12/12 steps done");
        find(&s, "1 inner");
        find(&s, "acc bias_mg.x");
        // A small terminal does not panic with the panels on.
        for (w, h) in [(20, 5), (1, 1), (80, 24), (0, 0), (160, 12)] {
            screen(&a, w, h);
        }
    }

    #[test]
    fn the_imu_panel_shows_the_calibrated_readouts_and_names_the_file() {
        let cal = ratectl_procedures::model::Calibration::thesis_table6();
        let mut a = app().with_calibration(&cal, "/tmp/x/cal.json");
        let s = screen(&a, 120, 40);
        find(&s, "calibrated (eq. 5.17/5.18) with /tmp/x/cal.json:");
        let sample = ImuSample {
            counter: 5,
            gyro_dps: [11.25, 1.5, -1.75],
            accel_g: [0.25, 0.5, 1.0],
            temp_c: 25.0,
            diag: 0,
            mag_ut: None,
        };
        a.on_imu(&[sample], BridgeStats::default(), 0.0);
        let c = a.calibrated().unwrap();
        let s = screen(&a, 120, 40);
        let row = s
            .iter()
            .position(|l| l.contains("calibrated (eq. 5.17/5.18) with /tmp/x/cal.json:"))
            .unwrap_or_else(|| panic!("no calibrated row:\n{}", s.join("\n")));
        // Raw above, calibrated below the label.
        assert!(
            squash(&s[row - 2]).contains("gyro gx +11.2500 gy +1.5000 gz -1.7500 °/s"),
            "{}",
            s[row - 2]
        );
        let want_g = format!(
            "gyro gx {:+9.4} gy {:+9.4} gz {:+9.4} °/s",
            c.gyro_dps[0], c.gyro_dps[1], c.gyro_dps[2]
        );
        let want_a = format!(
            "accel ax {:+9.5} ay {:+9.5} az {:+9.5} g",
            c.accel_g[0], c.accel_g[1], c.accel_g[2]
        );
        assert!(
            squash(&s[row + 1]).contains(&squash(&want_g)),
            "{} vs {want_g}",
            s[row + 1]
        );
        assert!(
            squash(&s[row + 2]).contains(&squash(&want_a)),
            "{} vs {want_a}",
            s[row + 2]
        );
        // The chart still has its header and room.
        find(&s, "chart: last 10 s of gx gy gz");
    }

    /// The columns of the IMU panel on a 120-column screen without a procedure (right of the axes panel).
    fn imu_columns(line: &str) -> String {
        line.chars().skip(56).collect()
    }

    #[test]
    fn the_allan_deviation_view_draws_both_charts_with_axes_and_legends() {
        let mut a = app().with_sample_rate(100.0);
        a.on_key(ch('v'));
        let s = screen(&a, 120, 40);
        find(&s, "IMU · Allan deviation");
        find(&s, "waiting for 64 samples at rest: 0 so far");
        assert!(s[39].contains("v live chart"), "{}", s[39]);
        // 2000 samples of white noise at 100 Hz: τ = 0.01 … 5.12 s, ADEV ~1e-3 °/s and ~1e-4 g.
        crate::tui::app::tests::feed(&mut a, 20, 100);
        let job = a.adev_job(0.0).unwrap();
        a.on_adev(job.run());
        for (w, zoom) in [(120, false), (120, true)] {
            a.zoom = zoom;
            let s = screen(&a, w, 40);
            let all = s.join("\n");
            find(&s, "static record 0m20s of 10m00s · 2000 samples at 100 Hz");
            find(&s, "overlapping ADEV, octave τ, of the latest 2000 samples");
            find(&s, "gyro ADEV (°/s)");
            find(&s, "accel ADEV (g)");
            // Side by side: one τ axis title under each chart.
            assert_eq!(find(&s, "τ s").matches("τ s").count(), 2, "{all}");
            // The legends name every channel, inside the panel.
            for name in CHANNELS {
                let line = find(&s, &format!("│{name}"));
                assert!(zoom || imu_columns(line).contains(name), "{name}: {line}");
            }
            // τ labels by decade, 0.01 s to 10 s, and deviation decades.
            // The τ axis under both charts: 0.01 … 10 s twice over.
            let x_axis = squash(find(&s, " 0.01 "));
            assert!(x_axis.contains("0.01 0.1 1 10 0.01 0.1 1 10"), "{x_axis}\n{all}");
            // Deviation decades beside each chart, gyro from 0.01 °/s, accel from 0.001 g down.
            let top = squash(find(&s, "┌──┐"));
            assert!(top.contains("0.01") && top.contains("0.001"), "{top}");
            find(&s, "1e-4");
        }
        // Motion clears the record, and the view says so.
        a.zoom = false;
        let mut st = idle();
        st[1] = axis(Mode::Rate, Interlock::Close, 0.0, 2.0);
        a.on_table(TableEvent::State(st));
        let s = screen(&a, 120, 40);
        find(&s, "cleared: the table moved (ADEV needs static data)");
        find(&s, "waiting for 64 samples at rest: 0 so far");
        // v again: the live chart.
        a.on_key(ch('v'));
        find(&screen(&a, 120, 40), "chart: last 10 s of gx gy gz");
    }
}
