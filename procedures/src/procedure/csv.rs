//! Offline input: samples recorded by other systems, as CSV with the header
//! `t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g`. `step` is the procedure's step index; 0 marks samples
//! outside any dwell, which are skipped. The noise analyses read the same file as one series ([`read_series`]),
//! ignoring `step`.

use crate::estimate::dwell::DwellStats;
use crate::estimate::fit::StepData;
use crate::procedure::Procedure;
use crate::{Error, Result};
use std::path::Path;

pub const HEADER: [&str; 8] = ["t_s", "step", "gx_dps", "gy_dps", "gz_dps", "ax_g", "ay_g", "az_g"];

/// Reads the CSV into one [`StepData`] per procedure step that has samples, in step order.
pub fn read(path: &Path, procedure: &Procedure) -> Result<Vec<StepData>> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| Error::Io(name.clone(), e))?;
    group_by_step(parse_stream(file, &name, &step_check(procedure))?, procedure)
}

/// [`read`] on bytes in memory.
pub fn parse(input: &[u8], name: &str, procedure: &Procedure) -> Result<Vec<StepData>> {
    group_by_step(parse_stream(input, name, &step_check(procedure))?, procedure)
}

/// A row's step must be one of the procedure's (0: outside any dwell).
fn step_check(procedure: &Procedure) -> impl Fn(&RowRef, Option<&RowRef>) -> Option<String> + Sync + '_ {
    move |row, _| {
        (row.step != 0 && procedure.step(row.step).is_none()).then(|| {
            format!(
                "step {} does not exist: procedure '{}' has steps 1 to {}",
                row.step,
                procedure.name,
                procedure.steps.len()
            )
        })
    }
}

fn group_by_step(c: Columns, procedure: &Procedure) -> Result<Vec<StepData>> {
    // The dwell's samples are collected first: its blocks (see [`DwellStats`]) are cut from its length.
    type Rows = (StepData, Vec<[f64; 3]>, Vec<[f64; 3]>);
    let mut steps: Vec<Option<Rows>> = vec![None; procedure.steps.len()];
    for i in 0..c.t_s.len() {
        let step = c.step[i];
        // Checked while parsing: every non-zero step exists.
        let Some(s) = (step != 0).then(|| procedure.step(step)).flatten() else {
            continue;
        };
        let slot = steps[step as usize - 1].get_or_insert_with(|| {
            let data = StepData {
                index: s.index,
                kind: s.kind,
                specific_force_g: s.specific_force_g,
                angular_rate_dps: s.angular_rate_dps,
                first_sample: (c.t_s[i] * procedure.sample_rate_hz).round().max(0.0) as u64,
                stats: DwellStats::new(0),
            };
            (data, Vec::new(), Vec::new())
        });
        slot.1.push(c.gyro_dps[i]);
        slot.2.push(c.accel_g[i]);
    }
    Ok(steps
        .into_iter()
        .flatten()
        .map(|(data, gyro, accel)| StepData {
            stats: DwellStats::from_samples(&gyro, &accel),
            ..data
        })
        .collect())
}

/// Every row of a CSV as one uniformly sampled series, for the noise analyses: the `step` column is
/// ignored, and `t_s` must increase by about `1/rate_hz` from row to row.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    pub t_s: Vec<f64>,
    pub gyro_dps: Vec<[f64; 3]>,
    pub accel_g: Vec<[f64; 3]>,
}

pub fn read_series(path: &Path, rate_hz: f64) -> Result<Series> {
    let name = path.display().to_string();
    check_rate(rate_hz)?;
    let file = std::fs::File::open(path).map_err(|e| Error::Io(name.clone(), e))?;
    into_series(parse_stream(file, &name, &series_check(rate_hz))?, &name)
}

/// [`read_series`] on bytes in memory.
pub fn parse_series(input: &[u8], name: &str, rate_hz: f64) -> Result<Series> {
    check_rate(rate_hz)?;
    into_series(parse_stream(input, name, &series_check(rate_hz))?, name)
}

fn check_rate(rate_hz: f64) -> Result<()> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Analysis(format!(
            "--rate-hz must be a positive number, got {rate_hz}"
        )));
    }
    Ok(())
}

/// `t_s` increases by about one sample period from row to row.
fn series_check(rate_hz: f64) -> impl Fn(&RowRef, Option<&RowRef>) -> Option<String> + Sync {
    let dt = 1.0 / rate_hz;
    move |row, prev| {
        let prev = prev?.t_s;
        let step = row.t_s - prev;
        if step <= 0.0 {
            return Some(format!("t_s is not increasing: {} after {prev}", row.t_s));
        }
        // A sample period off by half or more is a gap or a wrong --rate-hz, not jitter.
        ((step - dt).abs() > 0.5 * dt).then(|| {
            format!(
                "t_s steps by {step} s after {prev}, but --rate-hz {rate_hz} means {dt} s: the series must be \
                 uniformly sampled without gaps"
            )
        })
    }
}

fn into_series(c: Columns, name: &str) -> Result<Series> {
    if c.t_s.is_empty() {
        return Err(csv_error(name, 2, "no data rows".into()));
    }
    Ok(Series {
        t_s: c.t_s,
        gyro_dps: c.gyro_dps,
        accel_g: c.accel_g,
    })
}

fn csv_error(name: &str, line: usize, message: String) -> Error {
    Error::Csv {
        path: name.to_string(),
        line,
        message,
    }
}

/// One parsed row, as the per-row checks see it.
struct RowRef {
    t_s: f64,
    step: u32,
}

/// The parsed rows, column by column.
#[derive(Debug, Default)]
struct Columns {
    t_s: Vec<f64>,
    step: Vec<u32>,
    gyro_dps: Vec<[f64; 3]>,
    accel_g: Vec<[f64; 3]>,
}

impl Columns {
    fn with_capacity(n: usize) -> Self {
        Columns {
            t_s: Vec::with_capacity(n),
            step: Vec::with_capacity(n),
            gyro_dps: Vec::with_capacity(n),
            accel_g: Vec::with_capacity(n),
        }
    }

    fn append(&mut self, mut other: Columns) {
        self.t_s.append(&mut other.t_s);
        self.step.append(&mut other.step);
        self.gyro_dps.append(&mut other.gyro_dps);
        self.accel_g.append(&mut other.accel_g);
    }

    fn last(&self) -> Option<RowRef> {
        Some(RowRef {
            t_s: *self.t_s.last()?,
            step: *self.step.last()?,
        })
    }
}

/// How much of the input is read and parsed at a time: the input's share of memory stays this, whatever
/// the file's size.
const BLOCK: usize = 16 << 20;

/// The longest line taken (a row of this format is about 60 bytes): a file without line ends is refused
/// instead of read whole into memory.
const MAX_LINE: usize = 64 << 10;

/// A per-row check: the row, and the row before it (none for the first); `Some` is the error's message.
type Check<'a> = dyn Fn(&RowRef, Option<&RowRef>) -> Option<String> + Sync + 'a;

/// Parses a whole CSV: the header is checked, then the rows are read in blocks of [`BLOCK`] bytes, each
/// cut at a line end and parsed on every core in parallel (a row is independent of the others but for
/// `check`, which sees each row with the one before it). Every error names its line and, for a bad value,
/// its column. The format is this module's: eight numeric fields a row, spaces around a field and one
/// pair of quotes around it allowed (the `csv` crate reads each piece), CR LF or LF line ends, empty lines
/// skipped.
fn parse_stream(input: impl std::io::Read, name: &str, check: &Check<'_>) -> Result<Columns> {
    parse_stream_in(input, name, check, Sizes::DEFAULT)
}

/// How [`parse_stream`] cuts its input: blocks read at a time, and the smallest piece a block is cut into
/// for a thread of its own. Tests make them small, to cut everywhere.
#[derive(Clone, Copy)]
struct Sizes {
    block: usize,
    piece: usize,
}

impl Sizes {
    const DEFAULT: Sizes = Sizes {
        block: BLOCK,
        piece: 64 << 10,
    };
}

fn parse_stream_in(input: impl std::io::Read, name: &str, check: &Check<'_>, sizes: Sizes) -> Result<Columns> {
    use std::io::{BufRead as _, Read as _};
    let io = |e| Error::Io(name.to_string(), e);
    let too_long = |line: usize| csv_error(name, line, format!("line longer than {MAX_LINE} bytes"));
    let mut input = std::io::BufReader::new(input);
    // Lines consumed so far.
    let mut lines = 0usize;
    let mut text = Vec::new();
    loop {
        text.clear();
        let n = (&mut input)
            .take(MAX_LINE as u64 + 1)
            .read_until(b'\n', &mut text)
            .map_err(io)?;
        if n == 0 {
            return Err(csv_error(name, lines.max(1), "empty file: no header".into()));
        }
        lines += 1;
        if text.len() > MAX_LINE {
            return Err(too_long(lines));
        }
        let mut line = text.strip_suffix(b"\n").unwrap_or(&text);
        line = line.strip_suffix(b"\r").unwrap_or(line);
        if lines == 1 {
            line = line.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(line);
        }
        if !line.is_empty() {
            check_header(line, name, lines)?;
            break;
        }
    }
    let mut out = Columns::default();
    let mut buf: Vec<u8> = Vec::new();
    let mut eof = false;
    while !eof {
        // Appended as read: a small file costs its size, not a block.
        let want = sizes.block as u64;
        eof = (&mut input).take(want).read_to_end(&mut buf).map_err(io)? < sizes.block;
        // Whole lines; the last line of the input, without its line end, once it is all in.
        let cut = memchr::memrchr(b'\n', &buf).map_or(0, |i| i + 1);
        lines += parse_block(&buf[..cut], name, lines, &mut out, check, sizes.piece)?;
        buf.drain(..cut);
        if buf.len() > MAX_LINE {
            return Err(too_long(lines + 1));
        }
        if eof && !buf.is_empty() {
            parse_block(&buf, name, lines, &mut out, check, sizes.piece)?;
        }
    }
    Ok(out)
}

fn check_header(line: &[u8], name: &str, at: usize) -> Result<()> {
    let mut fields = csv::ByteRecord::new();
    reader(line)
        .read_byte_record(&mut fields)
        .map_err(|e| csv_error(name, at, e.to_string()))?;
    if fields.iter().ne(HEADER.iter().map(|h| h.as_bytes())) {
        let got: Vec<String> = fields.iter().map(|f| String::from_utf8_lossy(f).into_owned()).collect();
        return Err(csv_error(
            name,
            at,
            format!("header is '{}', expected '{}'", got.join(","), HEADER.join(",")),
        ));
    }
    Ok(())
}

/// The CSV reader every piece is read with: no header (it was read first), fields trimmed, any number of
/// fields a row (a wrong count is this module's error, naming the line).
fn reader(data: &[u8]) -> csv::Reader<&[u8]> {
    csv::ReaderBuilder::new()
        .has_headers(false)
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(data)
}

/// Parses whole lines (`block` ends at a line end or the input's end), `lines_before` lines into the file,
/// onto the rows in `out` (whose last is the row before them). Returns the lines they took.
fn parse_block(
    block: &[u8],
    name: &str,
    lines_before: usize,
    out: &mut Columns,
    check: &Check<'_>,
    piece_min: usize,
) -> Result<usize> {
    let parts = std::thread::available_parallelism().map_or(1, |n| n.get());
    // Cut into `parts` pieces at line ends; small blocks stay whole.
    let mut pieces = Vec::with_capacity(parts);
    let mut rest = block;
    while !rest.is_empty() {
        let want = (block.len() / parts).max(piece_min);
        let cut = if rest.len() <= want {
            rest.len()
        } else {
            memchr::memchr(b'\n', &rest[want..]).map_or(rest.len(), |i| want + i + 1)
        };
        pieces.push(&rest[..cut]);
        rest = &rest[cut..];
    }
    let results: Vec<std::result::Result<Piece, (usize, String)>> = if pieces.len() <= 1 {
        pieces.iter().map(|p| parse_piece(p, check)).collect()
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = pieces.iter().map(|p| s.spawn(|| parse_piece(p, check))).collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        })
    };
    let mut lines = lines_before;
    for r in results {
        // The first error in the file's order is the one reported: every piece before it parsed whole.
        let p = r.map_err(|(line, msg)| csv_error(name, lines + line, msg))?;
        if let (Some(before), Some(first)) = (out.last(), p.first) {
            // The piece's first row against the previous piece's last.
            let row = RowRef {
                t_s: p.rows.t_s[0],
                step: p.rows.step[0],
            };
            if let Some(msg) = check(&row, Some(&before)) {
                return Err(csv_error(name, lines + first, msg));
            }
        }
        lines += p.lines;
        out.append(p.rows);
    }
    Ok(lines - lines_before)
}

/// The line (1-based) of a byte of a text, for bytes asked in increasing order. Line numbers come from the
/// record's first byte, counted here: the `csv` reader's own count lags a line after a CR LF (it starts the
/// next record at the LF).
struct LineCounter<'t> {
    text: &'t [u8],
    counted_to: usize,
    newlines: usize,
}

impl LineCounter<'_> {
    /// The line of the record starting at `byte` (where the last one was, when the reader does not say).
    fn at(&mut self, byte: Option<u64>) -> usize {
        let mut b = byte
            .map_or(self.counted_to, |b| b as usize)
            .clamp(self.counted_to, self.text.len());
        while b < self.text.len() && matches!(self.text[b], b'\r' | b'\n') {
            b += 1;
        }
        self.newlines += memchr::memchr_iter(b'\n', &self.text[self.counted_to..b]).count();
        self.counted_to = b;
        self.newlines + 1
    }
}

/// What one piece of whole lines holds.
struct Piece {
    rows: Columns,
    /// The lines it took.
    lines: usize,
    /// The line of its first row, 1-based within the piece (none without a row).
    first: Option<usize>,
}

/// Parses one piece of whole lines, or says on which of its lines (1-based) its first error is, and what.
fn parse_piece(piece: &[u8], check: &Check<'_>) -> std::result::Result<Piece, (usize, String)> {
    // About 60 bytes a row in this format.
    let mut c = Columns::with_capacity(piece.len() / 48);
    let mut first = None;
    let mut prev: Option<RowRef> = None;
    let mut rd = reader(piece);
    let mut record = csv::ByteRecord::new();
    let mut lines = LineCounter {
        text: piece,
        counted_to: 0,
        newlines: 0,
    };
    loop {
        match rd.read_byte_record(&mut record) {
            Ok(false) => break,
            Ok(true) => {}
            Err(e) => {
                let at = lines.at(e.position().map(csv::Position::byte));
                return Err((at, e.to_string()));
            }
        }
        let line = lines.at(record.position().map(csv::Position::byte));
        if record.len() != HEADER.len() {
            return Err((
                line,
                format!("found a row of {} fields, expected {}", record.len(), HEADER.len()),
            ));
        }
        let text = |i: usize| String::from_utf8_lossy(&record[i]).into_owned();
        let step: u32 = std::str::from_utf8(&record[1])
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| (line, format!("column 2 (step) is '{}', not a step index", text(1))))?;
        let mut v = [0.0f64; 8];
        for (i, x) in v.iter_mut().enumerate().filter(|(i, _)| *i != 1) {
            *x = std::str::from_utf8(&record[i])
                .ok()
                .and_then(|s| s.parse::<f64>().ok())
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    (
                        line,
                        format!("column {} ({}) is '{}', not a finite number", i + 1, HEADER[i], text(i)),
                    )
                })?;
        }
        let row = RowRef { t_s: v[0], step };
        if let Some(msg) = check(&row, prev.as_ref()) {
            return Err((line, msg));
        }
        first.get_or_insert(line);
        prev = Some(row);
        c.t_s.push(v[0]);
        c.step.push(step);
        c.gyro_dps.push([v[2], v[3], v[4]]);
        c.accel_g.push([v[5], v[6], v[7]]);
    }
    // The lines it took: every one up to its end, empty ones after the last row included.
    let lines = memchr::memchr_iter(b'\n', piece).count() + usize::from(!piece.is_empty() && !piece.ends_with(b"\n"));
    Ok(Piece { rows: c, lines, first })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedure::{six_position, Context};

    fn p() -> Procedure {
        six_position(&Context::default())
    }

    #[test]
    fn rows_are_grouped_by_step_and_step_zero_is_skipped() {
        let text = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,0,9,9,9,9,9,9\n0.001,2,1,2,3,0.1,0.2,1.0\n0.002,2,1,2,3,0.1,0.2,1.0\n0.003,1,0,0,0,0,0,1\n";
        let d = parse(text.as_bytes(), "x.csv", &p()).unwrap();
        assert_eq!(
            d.iter().map(|s| (s.index, s.samples())).collect::<Vec<_>>(),
            [(1, 1), (2, 2)]
        );
        assert_eq!(d[1].mean_accel_g(), nalgebra::Vector3::new(0.1, 0.2, 1.0));
    }

    #[test]
    fn malformed_rows_name_their_line() {
        let text = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,1,0,0,0,0,0,1\n0.1,1,0,abc,0,0,0,1\n";
        let e = parse(text.as_bytes(), "x.csv", &p()).unwrap_err().to_string();
        assert!(
            e.starts_with("x.csv:3: ") && e.contains("gy_dps") && e.contains("abc"),
            "{e}"
        );
        let short = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,1,0,0,0,0,0,1\n0,1,0,0\n";
        let e = parse(short.as_bytes(), "x.csv", &p()).unwrap_err().to_string();
        assert!(e.starts_with("x.csv:3: "), "{e}");
        let bad_step = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,99,0,0,0,0,0,1\n";
        let e = parse(bad_step.as_bytes(), "x.csv", &p()).unwrap_err().to_string();
        assert!(e.starts_with("x.csv:2: ") && e.contains("step 99"), "{e}");
        let e = parse("t,step\n".as_bytes(), "x.csv", &p()).unwrap_err().to_string();
        assert!(e.starts_with("x.csv:1: ") && e.contains("expected"), "{e}");
    }

    /// Rows as a plain reading of the format gives them, line by line: the reference the parallel,
    /// block-wise reader is checked against.
    fn by_hand(text: &str) -> Vec<(u32, [f64; 7])> {
        text.lines()
            .skip(1)
            .map(|l| l.trim_end_matches('\r'))
            .filter(|l| !l.is_empty())
            .map(|l| {
                let f: Vec<&str> = l.split(',').map(|f| f.trim().trim_matches('"')).collect();
                let n = |i: usize| f[i].parse::<f64>().unwrap();
                (f[1].parse().unwrap(), [n(0), n(2), n(3), n(4), n(5), n(6), n(7)])
            })
            .collect()
    }

    /// A CSV of `rows` rows, with CR LF and LF line ends, empty lines, spaces and quotes mixed in.
    fn messy(rows: usize) -> String {
        let mut s = String::from("t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n");
        for i in 0..rows {
            let t = i as f64 * 0.001;
            let end = if i % 3 == 0 { "\r\n" } else { "\n" };
            if i % 17 == 5 {
                s.push('\n');
            }
            if i % 11 == 0 {
                s.push_str(&format!(
                    "{t}, {} ,\"{}\",-2.5e-3,{},0.01,0.02, 1.0{end}",
                    i % 7,
                    i,
                    i as f64 / 3.0
                ));
            } else {
                s.push_str(&format!(
                    "{t},{},{},-2.5e-3,{},0.01,0.02,1.0{end}",
                    i % 7,
                    i,
                    i as f64 / 3.0
                ));
            }
        }
        s
    }

    /// Cut into blocks and pieces of every small size, the reader gives what a plain line-by-line reading
    /// gives, and names the right line for an error anywhere, a check across two pieces included.
    #[test]
    fn blocks_and_pieces_cut_anywhere_read_as_one() {
        let text = messy(3000);
        let want = by_hand(&text);
        let none = |_: &RowRef, _: Option<&RowRef>| None;
        for (block, piece) in [(64, 1), (100, 37), (1000, 50), (4096, 4096), (1 << 20, 1 << 16)] {
            let sizes = Sizes { block, piece };
            let c = parse_stream_in(text.as_bytes(), "m.csv", &none, sizes).unwrap();
            let got: Vec<(u32, [f64; 7])> = (0..c.t_s.len())
                .map(|i| {
                    let (g, a) = (c.gyro_dps[i], c.accel_g[i]);
                    (c.step[i], [c.t_s[i], g[0], g[1], g[2], a[0], a[1], a[2]])
                })
                .collect();
            assert_eq!(got, want, "block {block}, piece {piece}");
            // A bad value far into the file: its line, whatever the cut.
            let lines: Vec<&str> = text.split('\n').collect();
            let at = 2500;
            let mut bad = lines.clone();
            bad[at - 1] = "0.5,1,0,zz,0,0,0,1";
            let e = parse_stream_in(bad.join("\n").as_bytes(), "m.csv", &none, sizes)
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with(&format!("m.csv:{at}: ")) && e.contains("zz"),
                "{block}/{piece}: {e}"
            );
            // The series check sees each row with the one before it, across blocks and pieces: a time that
            // goes back is named at its line.
            let mut back = lines.clone();
            let row_line = 1801;
            back[row_line - 1] = "0.0001,1,0,0,0,0,0,1";
            let e = parse_stream_in(back.join("\n").as_bytes(), "m.csv", &series_check(1000.0), sizes)
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with(&format!("m.csv:{row_line}: ")) && e.contains("not increasing"),
                "{block}/{piece}: {e}"
            );
        }
    }

    /// A file with no line end is refused once its one line is longer than the longest taken, not read
    /// whole into memory; an empty file has no header.
    #[test]
    fn no_line_ends_and_no_header_are_refused() {
        let none = |_: &RowRef, _: Option<&RowRef>| None;
        let mut long = String::from("t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n");
        long.push_str(&"1".repeat(MAX_LINE + 10));
        let e = parse_stream(long.as_bytes(), "l.csv", &none).unwrap_err().to_string();
        assert!(e.starts_with("l.csv:2: ") && e.contains("longer than"), "{e}");
        let e = parse_stream("1".repeat(MAX_LINE + 10).as_bytes(), "l.csv", &none)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("l.csv:1: ") && e.contains("longer than"), "{e}");
        for empty in ["", "\n\n", "\r\n"] {
            let e = parse_stream(empty.as_bytes(), "e.csv", &none).unwrap_err().to_string();
            assert!(e.contains("no header"), "{empty:?}: {e}");
        }
        // A byte-order mark before the header is not part of it.
        let bom = "\u{feff}t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,0,1,2,3,4,5,6\n";
        assert_eq!(parse_stream(bom.as_bytes(), "b.csv", &none).unwrap().t_s, [0.0]);
    }

    #[test]
    fn series_keep_every_row_and_refuse_bad_time_columns() {
        let ok = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0.000,0,1,2,3,4,5,6\n0.001,7,1,2,3,4,5,7\n";
        let s = parse_series(ok.as_bytes(), "n.csv", 1000.0).unwrap();
        assert_eq!(s.t_s, vec![0.0, 0.001]);
        assert_eq!(s.accel_g[1], [4.0, 5.0, 7.0]);
        let back = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0.002,0,1,2,3,4,5,6\n0.001,0,1,2,3,4,5,6\n";
        let e = parse_series(back.as_bytes(), "n.csv", 1000.0).unwrap_err().to_string();
        assert!(e.starts_with("n.csv:3: ") && e.contains("not increasing"), "{e}");
        let gap = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,0,1,2,3,4,5,6\n0.005,0,1,2,3,4,5,6\n";
        let e = parse_series(gap.as_bytes(), "n.csv", 1000.0).unwrap_err().to_string();
        assert!(e.starts_with("n.csv:3: ") && e.contains("uniformly"), "{e}");
        let nan = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,0,1,NaN,3,4,5,6\n";
        let e = parse_series(nan.as_bytes(), "n.csv", 1000.0).unwrap_err().to_string();
        assert!(e.starts_with("n.csv:2: ") && e.contains("gy_dps"), "{e}");
        assert!(parse_series(ok.as_bytes(), "n.csv", 0.0).is_err());
    }
}
