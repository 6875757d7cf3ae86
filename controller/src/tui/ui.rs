//! Rendering: `impl Widget for &App` draws the whole screen from the state, and nothing else.
//!
//! Layout, top to bottom: the title bar with the E-stop key (always on screen), the axes panel beside the
//! IMU panel, the log panel, the status line, and the footer with the keys that apply now. Overlays (help,
//! the demand form, questions) are drawn last, over the middle of the screen.

use super::app::{App, EStop, FormKind, Overlay, Panel, CHANNELS, HELP};
use ratatui::buffer::Buffer;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style, Stylize};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Axis, Block, Borders, Chart, Clear, Dataset, GraphType, LineGauge, Paragraph, Widget, Wrap};
use ratectl_drivers::table::{Interlock, Mode, AXIS_NAMES};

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
        let axes_w = (main.width * 45 / 100).max(main.width.min(56));
        let [axes, imu] = Layout::horizontal([Constraint::Length(axes_w), Constraint::Fill(1)]).areas(main);
        render_axes(self, axes, buf);
        render_imu(self, imu, buf);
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
    match &imu.last {
        Some(s) => {
            let mut gyro = vec![Span::raw("gyro  ")];
            let mut acc = vec![Span::raw("accel ")];
            for k in 0..3 {
                gyro.push(Span::styled(
                    format!("{} {:+9.4} ", CHANNELS[k], s.gyro_dps[k]),
                    Style::new().fg(CHANNEL_COLORS[k]),
                ));
                acc.push(Span::styled(
                    format!("{} {:+9.5} ", CHANNELS[k + 3], s.accel_g[k]),
                    Style::new().fg(CHANNEL_COLORS[k + 3]),
                ));
            }
            gyro.push(Span::raw("°/s"));
            acc.push(Span::raw("g"));
            lines.push(Line::from(gyro));
            lines.push(Line::from(acc));
        }
        None => lines.push(Line::raw("waiting for IMU samples…")),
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

fn render_overlay(app: &App, area: Rect, buf: &mut Buffer) {
    let (title, lines, width): (&str, Vec<Line>, u16) = match &app.overlay {
        Overlay::None => return,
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
        Overlay::ConfirmQuit => (
            "Quit",
            vec![
                Line::raw("The table is moving. Stop every axis (E-stop) and quit?").bold(),
                Line::raw("y: stop and quit · n: stay"),
            ],
            70,
        ),
    };
    let height = lines.len() as u16 + 2;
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
        };
        let stats = BridgeStats {
            frames: 1234,
            crc_errors: 2,
            bytes_dropped: 70,
            gaps: 1,
            samples_missing: 3,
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
}
