//! Typed extraction: the few fields an ingest maps, read off the CDR bytes
//! straight into numbers, with no value tree.
//!
//! A joint-state topic is most of a recording's messages, and ingest wants
//! two or three of each message's fields. Decoding the whole message into a
//! [`Value`] allocates its strings and every array only to drop them; a
//! [`Projection`] is compiled once per connection from the definition and
//! the field paths the topic map names, and per message it walks the bytes
//! with the decoder's own checks, keeping the wanted numbers in one reused
//! buffer and the wanted strings as places in the message.
//!
//! What it answers equals what the same lookups on the decoded [`Value`]
//! answer ([`Fields`] is implemented by both, and the tests hold them
//! equal on every recorded schema); a message it cannot read is handed to
//! the generic decoder, so errors are the decoder's. Paths it does not
//! cover (through an array of messages, into a ROS 1 time) make
//! [`Projection::compile`] give `None`, and that connection is decoded as
//! before.

use std::borrow::Cow;
use std::ops::Range;

use super::cdr::{self, Reader};
use super::msgdef::{ArrayKind, BaseType, FieldDef, MsgDef, Primitive, Schema};
use super::Value;

/// Field lookups by dotted path, as ingest makes them on a message.
pub trait Fields {
    /// Whether the message has a field at `path`.
    fn has(&self, path: &str) -> bool;
    /// A numeric scalar field as `f64`.
    fn number(&self, path: &str) -> Option<f64>;
    /// A numeric array (or scalar, as one value) as `f64`s.
    fn numbers(&self, path: &str) -> Option<Cow<'_, [f64]>>;
    /// An array of strings.
    fn strings(&self, path: &str) -> Option<Vec<&str>>;
    /// A `{sec, nanosec}` stamp in nanoseconds.
    fn stamp_ns(&self, path: &str) -> Option<i128>;
}

impl Fields for Value {
    fn has(&self, path: &str) -> bool {
        self.path(path).is_some()
    }
    fn number(&self, path: &str) -> Option<f64> {
        self.path(path)?.as_f64()
    }
    fn numbers(&self, path: &str) -> Option<Cow<'_, [f64]>> {
        self.path(path)?.to_f64_vec().map(Cow::Owned)
    }
    fn strings(&self, path: &str) -> Option<Vec<&str>> {
        self.path(path)?.to_strings()
    }
    fn stamp_ns(&self, path: &str) -> Option<i128> {
        self.path(path)?.as_stamp_ns()
    }
}

/// What one compiled path took from the last message.
#[derive(Debug, Clone, PartialEq)]
enum Cap {
    /// Not in the definition.
    Missing,
    /// In the definition but neither numbers nor strings (a string, a
    /// message, an array of messages or times).
    Other,
    Scalar(f64),
    /// A range of the number buffer.
    Numbers(Range<usize>),
    /// A range of the string buffer.
    Strings(Range<usize>),
}

/// How the walk treats one field of a message.
#[derive(Debug, Clone)]
enum Step {
    Skip,
    /// Take the field into capture slot `k`.
    Take(usize),
    /// A nested message some paths go into.
    Into(Vec<Step>),
    /// A nested message a path names whole (a stamp): slot `k` is `Other`,
    /// its numeric scalar fields are taken by the steps.
    Whole(usize, Vec<Step>),
}

/// The compiled reader of some paths of one message type.
#[derive(Debug, Clone)]
pub struct Projection {
    schema: Schema,
    steps: Vec<Step>,
    /// Per capture slot its path (as requested; stamp parts as
    /// `path.field`) and its value when the walk does not reach it.
    keys: Vec<String>,
    start: Vec<Cap>,
}

/// The reused buffers of a projection's reads.
#[derive(Debug, Default)]
pub struct Scratch {
    caps: Vec<Cap>,
    nums: Vec<f64>,
    /// Byte ranges of strings in the message (after the 4-byte header).
    strs: Vec<Range<usize>>,
}

/// One message as a projection read it.
pub struct Projected<'a> {
    projection: &'a Projection,
    scratch: &'a Scratch,
    body: &'a [u8],
}

impl Projection {
    /// The reader of `paths` (dotted, as [`Value::path`] takes them) for
    /// messages of `schema`; `None` where a path is one it does not cover.
    pub fn compile(schema: &Schema, paths: &[&str]) -> Option<Projection> {
        let root = schema.types.get(&schema.root)?;
        let mut p = Projection {
            schema: schema.clone(),
            steps: Vec::new(),
            keys: Vec::new(),
            start: Vec::new(),
        };
        let mut steps = vec![Step::Skip; root.fields.len()];
        for path in paths {
            if p.keys.iter().any(|k| k == path) {
                continue;
            }
            let parts: Vec<&str> = path.split('.').filter(|s| !s.is_empty()).collect();
            let k = p.slot(path, Cap::Missing);
            p.place(root, &mut steps, &parts, k)?;
        }
        p.steps = steps;
        Some(p)
    }

    fn slot(&mut self, key: &str, start: Cap) -> usize {
        self.keys.push(key.to_string());
        self.start.push(start);
        self.keys.len() - 1
    }

    /// Puts path `parts` (slot `k`) into the steps of `def`: `Some(false)`
    /// when the definition has no such field, `None` when the path is not
    /// one a projection covers.
    fn place(
        &mut self,
        def: &MsgDef,
        steps: &mut [Step],
        parts: &[&str],
        k: usize,
    ) -> Option<bool> {
        let (first, rest) = parts.split_first()?;
        if def.fields.is_empty() && *first == cdr::EMPTY_STRUCT_FIELD {
            return None;
        }
        let Some(i) = def.fields.iter().position(|f| f.name == *first) else {
            return Some(false);
        };
        let f = &def.fields[i];
        let nested = match &f.base {
            BaseType::Message(name) => Some(self.schema.types.get(name)?.clone()),
            BaseType::Primitive(_) => None,
        };
        match (rest.is_empty(), &nested, f.array, &steps[i]) {
            (true, _, _, Step::Skip) => {
                steps[i] = self.leaf(f, nested.as_ref(), k)?;
                Some(true)
            }
            // A path ends where another goes on, or runs into a taken field.
            (true, _, _, _) | (false, _, _, Step::Take(_) | Step::Whole(..)) => None,
            (false, Some(sub), ArrayKind::Single, _) => {
                let mut inner = match std::mem::replace(&mut steps[i], Step::Skip) {
                    Step::Into(s) => s,
                    _ => vec![Step::Skip; sub.fields.len()],
                };
                let found = self.place(sub, &mut inner, rest, k);
                steps[i] = Step::Into(inner);
                found
            }
            // Into an array's elements, or into a ROS 1 time/duration.
            (false, Some(_), _, _) => None,
            (false, None, _, _) => match f.base {
                BaseType::Primitive(Primitive::Time | Primitive::Duration) => None,
                _ => Some(false),
            },
        }
    }

    /// The step that takes a field a path names whole.
    fn leaf(&mut self, f: &FieldDef, nested: Option<&MsgDef>, k: usize) -> Option<Step> {
        let key = self.keys[k].clone();
        match (&f.base, nested) {
            (BaseType::Message(_), Some(sub)) if f.array == ArrayKind::Single => {
                let steps = sub
                    .fields
                    .iter()
                    .map(|g| {
                        let part = format!("{key}.{}", g.name);
                        match g.base {
                            BaseType::Primitive(p)
                                if cdr::is_number(p) && g.array == ArrayKind::Single =>
                            {
                                Step::Take(self.slot(&part, Cap::Missing))
                            }
                            // There, but not a number: a stamp of it is none.
                            _ => {
                                self.slot(&part, Cap::Other);
                                Step::Skip
                            }
                        }
                    })
                    .collect();
                Some(Step::Whole(k, steps))
            }
            (BaseType::Primitive(Primitive::Time | Primitive::Duration), _) => None,
            // Arrays of messages, times or wide strings decode to value
            // lists whose empty case reads as numbers: not covered.
            (BaseType::Message(_), _) => None,
            (BaseType::Primitive(Primitive::WString), _) if f.array != ArrayKind::Single => None,
            _ => Some(Step::Take(k)),
        }
    }

    /// Reads one CDR message (with its encapsulation header).
    pub fn read<'a>(
        &'a self,
        data: &'a [u8],
        scratch: &'a mut Scratch,
    ) -> Result<Projected<'a>, String> {
        scratch.caps.clear();
        scratch.caps.extend_from_slice(&self.start);
        scratch.nums.clear();
        scratch.strs.clear();
        let mut r = Reader::new(data)?;
        let root = cdr::lookup(&self.schema, &self.schema.root)?;
        let body = &data[4..];
        self.walk(&mut r, root, &self.steps, 0, scratch, body)?;
        r.finish()?;
        Ok(Projected {
            projection: self,
            scratch,
            body,
        })
    }

    fn walk(
        &self,
        r: &mut Reader,
        def: &MsgDef,
        steps: &[Step],
        depth: usize,
        out: &mut Scratch,
        body: &[u8],
    ) -> Result<(), String> {
        if depth > cdr::MAX_DEPTH || def.fields.is_empty() {
            // Nothing is taken there: the decoder's own walk (and errors).
            return r.skip_message(&self.schema, def, depth);
        }
        for (f, step) in def.fields.iter().zip(steps) {
            match step {
                Step::Skip => r.skip_field(&self.schema, f, depth)?,
                Step::Take(k) => out.caps[*k] = self.take(r, f, depth, out, body)?,
                Step::Into(inner) | Step::Whole(_, inner) => {
                    if let Step::Whole(k, _) = step {
                        out.caps[*k] = Cap::Other;
                    }
                    let BaseType::Message(name) = &f.base else {
                        unreachable!("nested steps are compiled for message fields only")
                    };
                    let sub = cdr::lookup(&self.schema, name)?;
                    self.walk(r, sub, inner, depth + 1, out, body)?;
                }
            }
        }
        Ok(())
    }

    /// One taken field: numbers into the number buffer, strings as places.
    fn take(
        &self,
        r: &mut Reader,
        f: &FieldDef,
        depth: usize,
        out: &mut Scratch,
        body: &[u8],
    ) -> Result<Cap, String> {
        let BaseType::Primitive(p) = f.base else {
            r.skip_field(&self.schema, f, depth)?;
            return Ok(Cap::Other);
        };
        let n = r.array_len(f)?;
        match (cdr::is_number(p), p, f.array) {
            (true, _, ArrayKind::Single) => {
                let mut v = 0.0;
                r.numbers(p, 1, &f.name, |x| v = x)?;
                Ok(Cap::Scalar(v))
            }
            (true, _, _) => {
                let from = out.nums.len();
                r.numbers(p, n, &f.name, |x| out.nums.push(x))?;
                Ok(Cap::Numbers(from..out.nums.len()))
            }
            (false, Primitive::String, a) if a != ArrayKind::Single => {
                let from = out.strs.len();
                for _ in 0..n {
                    let s = r.str_slice(&f.name, f.string_bound)?;
                    let at = s.as_ptr() as usize - body.as_ptr() as usize;
                    out.strs.push(at..at + s.len());
                }
                Ok(Cap::Strings(from..out.strs.len()))
            }
            _ => {
                r.skip_field(&self.schema, f, depth)?;
                Ok(Cap::Other)
            }
        }
    }
}

impl Projected<'_> {
    fn cap(&self, path: &str) -> Option<&Cap> {
        let k = self.projection.keys.iter().position(|k| k == path)?;
        Some(&self.scratch.caps[k])
    }
}

impl Fields for Projected<'_> {
    fn has(&self, path: &str) -> bool {
        !matches!(self.cap(path), None | Some(Cap::Missing))
    }
    fn number(&self, path: &str) -> Option<f64> {
        match self.cap(path)? {
            Cap::Scalar(v) => Some(*v),
            _ => None,
        }
    }
    fn numbers(&self, path: &str) -> Option<Cow<'_, [f64]>> {
        match self.cap(path)? {
            Cap::Scalar(v) => Some(Cow::Owned(vec![*v])),
            Cap::Numbers(r) => Some(Cow::Borrowed(&self.scratch.nums[r.clone()])),
            // A list of no strings reads as no numbers, as a decoded one does.
            Cap::Strings(r) if r.is_empty() => Some(Cow::Borrowed(&[])),
            _ => None,
        }
    }
    fn strings(&self, path: &str) -> Option<Vec<&str>> {
        let Cap::Strings(r) = self.cap(path)? else {
            return None;
        };
        self.scratch.strs[r.clone()]
            .iter()
            .map(|s| std::str::from_utf8(&self.body[s.clone()]).ok())
            .collect()
    }
    fn stamp_ns(&self, path: &str) -> Option<i128> {
        if self.cap(path)? != &Cap::Other {
            return None;
        }
        let part = |names: &[&str]| {
            let k = names.iter().find(|n| self.has(&format!("{path}.{n}")))?;
            self.number(&format!("{path}.{k}"))
        };
        let sec = part(&["sec", "secs"])? as i128;
        let nsec = part(&["nanosec", "nsec", "nsecs"])? as i128;
        Some(sec * 1_000_000_000 + nsec)
    }
}
