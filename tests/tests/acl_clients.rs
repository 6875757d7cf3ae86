//! What two public ACUTROL3000 host programs send, replayed against `sim-table` on one TCP connection with
//! the real framing, each reply checked: IEAv-EFO/acutrol3000 (`python/acutrol3000.py`, the LabVIEW VIs)
//! and AcutronicRobotics/acutrol (`acutrol.py`, `ac117.json`), in the order the programs send them, and the
//! chained forms of TM-8004 §2's examples. The frame is decoded here from the manual's description.
//!
//! The figure it prints: "N of N accepted". One command the programs send is refused by design and listed
//! apart: `:con:osc 1,Enable,…` asks the oscillator to be summed into the other modes, which the simulator
//! does not do (its own Synthesis mode runs without it; the IEAv-EFO program notes the command did not work
//! on its real controller either). It must stay refused with a clear error, so that the day it is served
//! this test is updated, not silently passed.

use ratectl_tests::Sim;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// What a reply must be.
#[derive(Clone, Copy)]
enum Want {
    /// A success without data: CR/LF as its text.
    Done,
    /// Values, `;`-separated, each this many `,`-separated numbers.
    Numbers(&'static [usize]),
    /// Not a command: the host program waits (it sleeps) until axis 1 is at rest.
    AtRest,
    /// This text exactly (case-insensitive).
    Word(&'static str),
    /// Any non-empty text.
    Text,
}

struct Conn(TcpStream);

impl Conn {
    /// One message and its reply frame: (error code, text as sent).
    /// Polls `:R:V? 1` until axis 1 is at rest (zero rate, the same position twice, 20 ms apart): the
    /// program's sleeps, without guessing their length.
    fn wait_at_rest(&mut self) -> Result<(), String> {
        let t0 = std::time::Instant::now();
        let mut last = String::new();
        while t0.elapsed() < Duration::from_secs(20) {
            let (code, text) = self.ask(":R:V? 1");
            let v: Vec<&str> = text.trim().split(';').collect();
            if code == 0 && v.len() == 3 && v[1].parse::<f64>() == Ok(0.0) && text == last {
                return Ok(());
            }
            last = text;
            std::thread::sleep(Duration::from_millis(20));
        }
        Err("axis 1 never came to rest".into())
    }

    fn ask(&mut self, line: &str) -> (u32, String) {
        self.0.write_all(format!("{line}\r\n").as_bytes()).unwrap();
        let mut header = [0u8; 8];
        self.0
            .read_exact(&mut header)
            .unwrap_or_else(|e| panic!("{line}: no reply header: {e}"));
        let code = u32::from_le_bytes(header[..4].try_into().unwrap());
        let len = u32::from_le_bytes(header[4..].try_into().unwrap()) as usize;
        assert!(len <= 32_768, "{line}: length {len}");
        let mut text = vec![0u8; len];
        self.0.read_exact(&mut text).unwrap();
        (code, String::from_utf8(text).unwrap())
    }
}

fn check(line: &str, code: u32, text: &str, want: Want) -> Result<(), String> {
    if code != 0 {
        return Err(format!("{line}: error {code}: {}", text.trim_end()));
    }
    if !text.ends_with("\r\n") {
        return Err(format!("{line}: text {text:?} does not end in CR/LF"));
    }
    let t = text.trim_end();
    let ok = match want {
        Want::Done => t.is_empty(),
        Want::Word(w) => t.eq_ignore_ascii_case(w),
        Want::Text => !t.is_empty(),
        Want::AtRest => unreachable!("not a command"),
        Want::Numbers(shape) => {
            let parts: Vec<&str> = t.split(';').collect();
            parts.len() == shape.len()
                && parts.iter().zip(shape).all(|(p, &n)| {
                    let nums: Vec<&str> = p.split(',').collect();
                    nums.len() == n && nums.iter().all(|v| v.trim().parse::<f64>().is_ok_and(f64::is_finite))
                })
        }
    };
    if ok {
        Ok(())
    } else {
        Err(format!("{line}: reply {t:?} is not the one expected"))
    }
}

const ONE: &[usize] = &[1];

/// IEAv-EFO/acutrol3000: `initialize()` (whose `stop()` passes through Synthesis), `limits()`,
/// `set_limits()`, `send_rate()`, `status()`, `check_error()`, `send_position()`, `send_delta_position()`,
/// `set_oscillation()`'s query, `send_oscillation()`, `terminate()`.
const IEAV: &[(&str, Want)] = &[
    ("*idn?", Want::Text),
    (":Interlock:Reset", Want::Done),
    (":mode:off 1", Want::Done),
    (":int:close 1", Want::Done),
    (":mode:synt 1", Want::Done),
    (":dem:osc 1,0,0,0", Want::Done),
    (":mode:rate 1", Want::Done),
    (":dem:rate 1,0", Want::Done),
    (":limit:absolute? 1", Want::Numbers(&[2])),
    (":limit:acc? pos,1", Want::Numbers(ONE)),
    (":limit:acc? rate,1", Want::Numbers(ONE)),
    (":limit:acc? synt,1", Want::Numbers(ONE)),
    (":limit:rate? pos,1", Want::Numbers(ONE)),
    (":limit:rate? rate,1", Want::Numbers(ONE)),
    (":limit:rate? synt,1", Want::Numbers(ONE)),
    (":lim:acc pos,1,100", Want::Done),
    (":lim:acc rate,1,100", Want::Done),
    (":lim:acc synt,1,100", Want::Done),
    (":lim:rate pos,1,200", Want::Done),
    (":lim:rate rate,1,200", Want::Done),
    (":lim:rate synt,1,200", Want::Done),
    (":mode? 1", Want::Word("Rate")),
    (":mode 1,rate", Want::Done),
    (":dem:rate 1,10", Want::Done),
    (":read:pos? 1;rate? 1;acc? 1", Want::Numbers(&[1, 1, 1])),
    (":read:rate? 1", Want::Numbers(ONE)),
    (":read:pos? 1", Want::Numbers(ONE)),
    (":read:acc? 1", Want::Numbers(ONE)),
    (":interlock? 1", Want::Word("Close")),
    ("*stb?", Want::Numbers(ONE)),
    (":mode:rate 1", Want::Done),
    (":dem:rate 1,0", Want::Done),
    (":mode 1,pos", Want::Done),
    (":mode? 1", Want::Word("Position")),
    (":dem:pos 1,45", Want::Done),
    (":dem:delta 1,10", Want::Done),
    ("", Want::AtRest),
    (":con:osc? 1", Want::Text),
    (":mode:synt 1", Want::Done),
    (":dem:osc 1,1,0.5,0", Want::Done),
    (":mode? 1", Want::Word("Synthesis")),
    (":dem:osc? 1", Want::Numbers(&[1, 1, 1])),
    (":mode:synt 1", Want::Done),
    (":dem:osc 1,0,0,0", Want::Done),
    (":mode:rate 1", Want::Done),
    (":dem:rate 1,0", Want::Done),
    (":int:open 1", Want::Done),
];

/// AcutronicRobotics/acutrol: `startup` of `ac117.json`, `status()`, `command_position()`,
/// `command_rate()`, `shutdown`. Its client expects `OK` after the header; TM-9389 (build 1848) says
/// CR/LF, which is what is checked.
const ACUTRONIC_ROBOTICS: &[(&str, Want)] = &[
    (":utility:lockout on", Want::Done),
    (":interlock:open 1", Want::Done),
    (":interlock:reset 1", Want::Done),
    (":interlock:close 1", Want::Done),
    (":read:rate 1", Want::Numbers(ONE)),
    (":read:position 1", Want::Numbers(ONE)),
    (":mode:position 1", Want::Done),
    (":demand:position 1, 045.000", Want::Done),
    (":mode:rate 1", Want::Done),
    (":demand:rate 1, 010.000", Want::Done),
    (":demand:rate 1, 000.000", Want::Done),
    (":mode:off 1", Want::Done),
    (":interlock:open 1", Want::Done),
];

/// TM-8004 §2's own examples of chaining, and the lockout's query; first a mode chosen before the servo
/// (every interlock is open here), as a new user tries it.
const MANUAL: &[(&str, Want)] = &[
    (":m:p ALL", Want::Done),
    (":Interlock:Close ALL", Want::Done),
    (":M? 3", Want::Word("Position")),
    (":Mode:Position 1;Rate 2", Want::Done),
    (":Dem:Pos 1,10.5;:Mode:Pos 2;Rate 3", Want::Done),
    ("Demand:Position 1,10.5", Want::Done),
    (":Dem:Pos 1,10.50000", Want::Done),
    (":D:P 1,10.5", Want::Done),
    (":R:P? 1;P? 2;P? 3", Want::Numbers(&[1, 1, 1])),
    (":MODE? 1;:mode? 2", Want::Text),
    (":U:L?", Want::Word("ON")),
    (":Query:System?", Want::Numbers(&[3])),
    (":Mode:Off ALL;:Interlock:Open ALL", Want::Done),
];

/// Sent by a host program, refused by design (see the top of this file).
const REFUSED_BY_DESIGN: &[&str] = &[":con:osc 1,Enable,2.0,0.1,Pos,Lin"];

#[test]
fn the_public_host_programs_commands_are_accepted_with_the_real_framing() {
    let sim = Sim::start(&["--no-pty", "--time-scale", "10", "--acl-tcp", "127.0.0.1:0"]);
    let addr = sim.acl_tcp.clone().expect("the simulator serves ACL on TCP");
    let s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut c = Conn(s);
    let mut failures = Vec::new();
    let mut n = 0;
    for (program, seq) in [
        ("IEAv-EFO", IEAV),
        ("AcutronicRobotics", ACUTRONIC_ROBOTICS),
        ("TM-8004", MANUAL),
    ] {
        for &(line, want) in seq {
            if let Want::AtRest = want {
                if let Err(e) = c.wait_at_rest() {
                    failures.push(format!("{program}: {e}"));
                }
                continue;
            }
            n += 1;
            let (code, text) = c.ask(line);
            if let Err(e) = check(line, code, &text, want) {
                failures.push(format!("{program}: {e}"));
            }
        }
    }
    let mut refused = 0;
    for line in REFUSED_BY_DESIGN {
        let (code, text) = c.ask(line);
        assert!(
            code != 0 && text.contains("does not sum the oscillator"),
            "{line}: served now ({code}, {text:?}): move it up"
        );
        refused += 1;
    }
    eprintln!(
        "{} of {n} accepted; {refused} refused by design (the oscillator summed into other modes)",
        n - failures.len()
    );
    assert!(failures.is_empty(), "refused or wrong:\n{}", failures.join("\n"));
}

/// TM-8004's syntax errors stay errors: a comma between header and arguments, a semicolon inside a header,
/// a misspelling, ALL in a query, a command outside the current subsystem, and a DeltaPosition over 180°.
#[test]
fn what_the_manual_calls_errors_are_refused() {
    let sim = Sim::start(&["--no-pty", "--acl-tcp", "127.0.0.1:0"]);
    let addr = sim.acl_tcp.clone().expect("the simulator serves ACL on TCP");
    let s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut c = Conn(s);
    for line in [
        ":D:P,3,10.5",
        ":Dem;Pos 3,10.5",
        ":Demand:Posn 3,10.5",
        ":R:P? ALL",
        ":R:P? 1;Mode? 1",
        ":Interlock:Close 1;:Mode:Position 1;:Dem:Delta 1,180.5",
    ] {
        let (code, text) = c.ask(line);
        assert!(code >= 100, "{line}: accepted ({code}, {text:?})");
        assert!(text.ends_with("\r\n") && text.trim().len() > 3, "{line}: {text:?}");
    }
}
