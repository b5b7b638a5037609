//! ROS 2 CDR (XCDR1) decoding, driven by a parsed message definition.
//!
//! Decoding walks the [`Schema`] instead of generated code so that custom
//! message types recorded with their definitions decode without a build step.
//! Alignment is relative to the end of the 4-byte encapsulation header, as
//! in Fast-DDS/rmw and `rosbags`; 8-byte primitives align to 8 (XCDR1, not
//! XCDR2's 4). Every count and length is checked against the bytes that
//! remain before anything is allocated, so a corrupt message is an error,
//! never a panic or a huge allocation.

use super::msgdef::{ArrayKind, BaseType, FieldDef, MsgDef, Primitive, Schema};
use super::Value;

/// Trailing bytes accepted after the last field: CDR writers pad a message
/// to a multiple of 4, and `rosbags` accepts up to 3 bytes of slack.
pub const MAX_TRAILING: usize = 3;

/// Nesting deeper than this is treated as a recursive definition.
pub(crate) const MAX_DEPTH: usize = 64;

/// The field ROS 2 adds to messages without fields (`std_msgs/msg/Empty`,
/// empty service requests): IDL structs need at least one member.
pub const EMPTY_STRUCT_FIELD: &str = "structure_needs_at_least_one_member";

/// Decode one CDR message (with its encapsulation header) of `schema.root`.
pub fn decode(schema: &Schema, data: &[u8]) -> Result<Value, String> {
    let mut r = Reader::new(data)?;
    let root = schema
        .types
        .get(&schema.root)
        .ok_or_else(|| format!("root type {} is not in the schema", schema.root))?;
    let v = r.message(schema, root, 0)?;
    r.finish()?;
    Ok(v)
}

/// A cursor over the bytes after the encapsulation header.
pub(crate) struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    le: bool,
}

impl<'a> Reader<'a> {
    /// Checks the encapsulation header: `00 01` little endian, `00 00` big
    /// endian (the two option bytes are ignored, as `rosbags` does).
    pub(crate) fn new(data: &'a [u8]) -> Result<Self, String> {
        if data.len() < 4 {
            return Err(format!(
                "{} bytes: shorter than the 4-byte CDR encapsulation header",
                data.len()
            ));
        }
        let le = match (data[0], data[1]) {
            (0, 1) => true,
            (0, 0) => false,
            (a, b) => {
                let name = match (a, b) {
                    (0, 2) | (0, 3) => "PL_CDR (XCDR1 parameter list)",
                    (0, 6) | (0, 7) => "CDR2 (XCDR2)",
                    (0, 8) | (0, 9) => "D_CDR2 (XCDR2 delimited)",
                    (0, 10) | (0, 11) => "PL_CDR2 (XCDR2 parameter list)",
                    _ => "unknown",
                };
                return Err(format!(
                    "encapsulation {a:02x} {b:02x} ({name}) is not supported: only CDR_LE (00 01) and CDR_BE (00 00)"
                ));
            }
        };
        Ok(Reader {
            buf: &data[4..],
            pos: 0,
            le,
        })
    }

    pub(crate) fn finish(&self) -> Result<(), String> {
        let rest = self.buf.len() - self.pos;
        if rest > MAX_TRAILING {
            return Err(format!(
                "{rest} bytes left after the last field (at most {MAX_TRAILING} bytes of padding allowed)"
            ));
        }
        Ok(())
    }

    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn align(&mut self, n: usize) -> Result<(), String> {
        let pad = (n - self.pos % n) % n;
        if pad > self.remaining() {
            return Err(format!(
                "message ends at byte {} inside alignment padding",
                self.pos + 4
            ));
        }
        self.pos += pad;
        Ok(())
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        if n > self.remaining() {
            return Err(format!(
                "{what}: needs {n} bytes at byte {}, only {} left",
                self.pos + 4,
                self.remaining()
            ));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn fixed<const N: usize>(&mut self, what: &str) -> Result<[u8; N], String> {
        self.align(N)?;
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        if !self.le {
            a.reverse();
        }
        Ok(a)
    }

    pub(crate) fn u8(&mut self, what: &str) -> Result<u8, String> {
        Ok(self.take(1, what)?[0])
    }
    pub(crate) fn u16(&mut self, what: &str) -> Result<u16, String> {
        Ok(u16::from_le_bytes(self.fixed::<2>(what)?))
    }
    pub(crate) fn u32(&mut self, what: &str) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.fixed::<4>(what)?))
    }
    pub(crate) fn u64(&mut self, what: &str) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.fixed::<8>(what)?))
    }

    pub(crate) fn string(&mut self, what: &str, bound: Option<usize>) -> Result<String, String> {
        Ok(self.str_slice(what, bound)?.to_string())
    }

    /// A string's text where it lies in the message, checked as
    /// [`Reader::string`] checks it, copied nowhere.
    pub(crate) fn str_slice(
        &mut self,
        what: &str,
        bound: Option<usize>,
    ) -> Result<&'a str, String> {
        let len = self.u32(what)? as usize;
        if len == 0 {
            return Err(format!(
                "{what}: string length 0 (CDR strings include their NUL)"
            ));
        }
        let bytes = self.take(len, what)?;
        if bytes[len - 1] != 0 {
            return Err(format!("{what}: string is not NUL-terminated"));
        }
        let s = std::str::from_utf8(&bytes[..len - 1])
            .map_err(|e| format!("{what}: string is not UTF-8: {e}"))?;
        if let Some(b) = bound {
            if s.len() > b {
                return Err(format!(
                    "{what}: string of {} bytes exceeds bound {b}",
                    s.len()
                ));
            }
        }
        Ok(s)
    }

    /// `wstring`: u32 count of UTF-16 code units, then the units (no NUL).
    fn wstring(&mut self, what: &str, bound: Option<usize>) -> Result<String, String> {
        let n = self.u32(what)? as usize;
        let bytes = n
            .checked_mul(2)
            .filter(|&b| b <= self.remaining())
            .ok_or_else(|| format!("{what}: wstring of {n} code units runs past the end"))?;
        if let Some(b) = bound {
            if n > b {
                return Err(format!("{what}: wstring of {n} units exceeds bound {b}"));
            }
        }
        let raw = self.take(bytes, what)?;
        let units: Vec<u16> = raw
            .chunks_exact(2)
            .map(|c| {
                if self.le {
                    u16::from_le_bytes([c[0], c[1]])
                } else {
                    u16::from_be_bytes([c[0], c[1]])
                }
            })
            .collect();
        String::from_utf16(&units).map_err(|e| format!("{what}: wstring is not UTF-16: {e}"))
    }

    /// A sequence count, checked against the bytes left (each element
    /// takes at least `min_size` bytes) and against the bound.
    pub(crate) fn count(
        &mut self,
        what: &str,
        min_size: usize,
        bound: Option<usize>,
    ) -> Result<usize, String> {
        let n = self.u32(what)? as usize;
        if let Some(b) = bound {
            if n > b {
                return Err(format!(
                    "{what}: sequence of {n} elements exceeds bound {b}"
                ));
            }
        }
        if n.saturating_mul(min_size.max(1)) > self.remaining() {
            return Err(format!(
                "{what}: sequence of {n} elements needs more than the {} bytes left",
                self.remaining()
            ));
        }
        Ok(n)
    }

    /// `n` packed primitives of `size` bytes (aligned first when `n > 0`).
    fn packed<T, const N: usize>(
        &mut self,
        n: usize,
        what: &str,
        conv: impl Fn([u8; N]) -> T,
    ) -> Result<Vec<T>, String> {
        let mut out = Vec::with_capacity(n);
        self.packed_each::<N>(n, what, |a| out.push(conv(a)))?;
        Ok(out)
    }

    /// `n` packed primitives of `N` bytes, each handed over in little-endian
    /// byte order (aligned first when `n > 0`).
    fn packed_each<const N: usize>(
        &mut self,
        n: usize,
        what: &str,
        mut each: impl FnMut([u8; N]),
    ) -> Result<(), String> {
        if n == 0 {
            return Ok(());
        }
        self.align(N)?;
        let total = n
            .checked_mul(N)
            .ok_or_else(|| format!("{what}: array too large"))?;
        let raw = self.take(total, what)?;
        for c in raw.chunks_exact(N) {
            let mut a = [0u8; N];
            a.copy_from_slice(c);
            if !self.le {
                a.reverse();
            }
            each(a);
        }
        Ok(())
    }

    pub(crate) fn f64s(&mut self, n: usize, what: &str) -> Result<Vec<f64>, String> {
        self.packed::<f64, 8>(n, what, f64::from_le_bytes)
    }
    pub(crate) fn bytes(&mut self, n: usize, what: &str) -> Result<Vec<u8>, String> {
        Ok(self.take(n, what)?.to_vec())
    }

    fn message(&mut self, schema: &Schema, def: &MsgDef, depth: usize) -> Result<Value, String> {
        if depth > MAX_DEPTH {
            return Err(format!("{}: nesting deeper than {MAX_DEPTH}", def.name));
        }
        if def.fields.is_empty() {
            let v = self.u8(&format!("{}.{EMPTY_STRUCT_FIELD}", def.name))?;
            return Ok(Value::Struct(vec![(
                EMPTY_STRUCT_FIELD.to_string(),
                Value::U8(v),
            )]));
        }
        let mut out = Vec::with_capacity(def.fields.len());
        for f in &def.fields {
            let v = self.field(schema, f, depth)?;
            out.push((f.name.clone(), v));
        }
        Ok(Value::Struct(out))
    }

    fn field(&mut self, schema: &Schema, f: &FieldDef, depth: usize) -> Result<Value, String> {
        if f.array == ArrayKind::Single {
            return self.single(schema, f, depth);
        }
        let n = self.array_len(f)?;
        let what = f.name.as_str();
        match &f.base {
            BaseType::Primitive(p) => self.prim_array(*p, n, f, what),
            BaseType::Message(name) => {
                let def = lookup(schema, name)?;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.message(schema, def, depth + 1)?);
                }
                Ok(Value::Array(items))
            }
        }
    }

    /// The element count of an array field (read from the message unless
    /// fixed), checked against its bound and the bytes left.
    pub(crate) fn array_len(&mut self, f: &FieldDef) -> Result<usize, String> {
        let what = f.name.as_str();
        let n = match f.array {
            ArrayKind::Single => 1,
            ArrayKind::Fixed(n) => n,
            ArrayKind::Unbounded | ArrayKind::Bounded(_) => {
                let bound = match f.array {
                    ArrayKind::Bounded(b) => Some(b),
                    _ => None,
                };
                let min = match &f.base {
                    BaseType::Primitive(p) => primitive_min_size(*p),
                    BaseType::Message(_) => 1,
                };
                self.count(what, min, bound)?
            }
        };
        // A fixed array's length comes from the definition, not the file;
        // still check it fits before allocating.
        if let BaseType::Primitive(p) = &f.base {
            if n.saturating_mul(primitive_min_size(*p)) > self.remaining() {
                return Err(format!(
                    "{what}: array of {n} elements needs more than the {} bytes left",
                    self.remaining()
                ));
            }
        } else if n > self.remaining() {
            return Err(format!(
                "{what}: array of {n} messages needs more than the {} bytes left",
                self.remaining()
            ));
        }
        Ok(n)
    }

    fn prim_array(
        &mut self,
        p: Primitive,
        n: usize,
        f: &FieldDef,
        what: &str,
    ) -> Result<Value, String> {
        use Primitive as P;
        Ok(match p {
            P::Bool => Value::Bools(self.bytes(n, what)?.into_iter().map(|b| b != 0).collect()),
            P::Byte | P::Char | P::U8 => Value::U8s(self.bytes(n, what)?),
            P::I8 => Value::I8s(self.bytes(n, what)?.into_iter().map(|b| b as i8).collect()),
            P::I16 => Value::I16s(self.packed::<i16, 2>(n, what, i16::from_le_bytes)?),
            P::U16 => Value::U16s(self.packed::<u16, 2>(n, what, u16::from_le_bytes)?),
            P::I32 => Value::I32s(self.packed::<i32, 4>(n, what, i32::from_le_bytes)?),
            P::U32 => Value::U32s(self.packed::<u32, 4>(n, what, u32::from_le_bytes)?),
            P::I64 => Value::I64s(self.packed::<i64, 8>(n, what, i64::from_le_bytes)?),
            P::U64 => Value::U64s(self.packed::<u64, 8>(n, what, u64::from_le_bytes)?),
            P::F32 => Value::F32s(self.packed::<f32, 4>(n, what, f32::from_le_bytes)?),
            P::F64 => Value::F64s(self.f64s(n, what)?),
            P::String | P::WString | P::Time | P::Duration => {
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.prim(p, f, what)?);
                }
                Value::Array(items)
            }
        })
    }

    fn single(&mut self, schema: &Schema, f: &FieldDef, depth: usize) -> Result<Value, String> {
        match &f.base {
            BaseType::Primitive(p) => self.prim(*p, f, &f.name),
            BaseType::Message(name) => {
                let def = lookup(schema, name)?;
                self.message(schema, def, depth + 1)
            }
        }
    }

    fn prim(&mut self, p: Primitive, f: &FieldDef, what: &str) -> Result<Value, String> {
        use Primitive as P;
        Ok(match p {
            P::Bool => Value::Bool(self.u8(what)? != 0),
            P::Byte | P::Char | P::U8 => Value::U8(self.u8(what)?),
            P::I8 => Value::I8(self.u8(what)? as i8),
            P::I16 => Value::I16(self.u16(what)? as i16),
            P::U16 => Value::U16(self.u16(what)?),
            P::I32 => Value::I32(self.u32(what)? as i32),
            P::U32 => Value::U32(self.u32(what)?),
            P::I64 => Value::I64(self.u64(what)? as i64),
            P::U64 => Value::U64(self.u64(what)?),
            P::F32 => Value::F32(f32::from_bits(self.u32(what)?)),
            P::F64 => Value::F64(f64::from_bits(self.u64(what)?)),
            P::String => Value::String(self.string(what, f.string_bound)?),
            P::WString => Value::String(self.wstring(what, f.string_bound)?),
            // ROS 1 builtins have no CDR form of their own; decode them the
            // way ROS 2 lays out builtin_interfaces/Time and Duration.
            P::Time => Value::Struct(vec![
                ("sec".into(), Value::U32(self.u32(what)?)),
                ("nsec".into(), Value::U32(self.u32(what)?)),
            ]),
            P::Duration => Value::Struct(vec![
                ("sec".into(), Value::I32(self.u32(what)? as i32)),
                ("nsec".into(), Value::I32(self.u32(what)? as i32)),
            ]),
        })
    }
}

/// Walking past what a projection does not take: the checks of decoding
/// (alignment, counts, bounds, NUL and UTF-8 of strings), nothing built.
impl<'a> Reader<'a> {
    pub(crate) fn skip_message(
        &mut self,
        schema: &Schema,
        def: &MsgDef,
        depth: usize,
    ) -> Result<(), String> {
        if depth > MAX_DEPTH {
            return Err(format!("{}: nesting deeper than {MAX_DEPTH}", def.name));
        }
        if def.fields.is_empty() {
            self.u8(&format!("{}.{EMPTY_STRUCT_FIELD}", def.name))?;
        }
        for f in &def.fields {
            self.skip_field(schema, f, depth)?;
        }
        Ok(())
    }

    pub(crate) fn skip_field(
        &mut self,
        schema: &Schema,
        f: &FieldDef,
        depth: usize,
    ) -> Result<(), String> {
        let n = self.array_len(f)?;
        match &f.base {
            BaseType::Message(name) => {
                let def = lookup(schema, name)?;
                for _ in 0..n {
                    self.skip_message(schema, def, depth + 1)?;
                }
                Ok(())
            }
            BaseType::Primitive(p) if is_number(*p) => self.numbers(*p, n, &f.name, |_| ()),
            BaseType::Primitive(p) => {
                for _ in 0..n {
                    self.skip_text_or_time(*p, f)?;
                }
                Ok(())
            }
        }
    }

    fn skip_text_or_time(&mut self, p: Primitive, f: &FieldDef) -> Result<(), String> {
        let what = f.name.as_str();
        match p {
            Primitive::String => self.str_slice(what, f.string_bound).map(drop),
            Primitive::WString => self.wstring(what, f.string_bound).map(drop),
            _ => {
                self.u32(what)?;
                self.u32(what).map(drop)
            }
        }
    }

    /// `n` numbers of primitive `p` (one for a scalar: `n = 1` reads it the
    /// way a single field is read), each as the `f64` that
    /// [`Value::as_f64`] gives for the decoded value.
    pub(crate) fn numbers(
        &mut self,
        p: Primitive,
        n: usize,
        what: &str,
        mut each: impl FnMut(f64),
    ) -> Result<(), String> {
        use Primitive as P;
        match p {
            P::Bool => self.packed_each::<1>(n, what, |a| each((a[0] != 0) as u8 as f64)),
            P::Byte | P::Char | P::U8 => self.packed_each::<1>(n, what, |a| each(a[0] as f64)),
            P::I8 => self.packed_each::<1>(n, what, |a| each(a[0] as i8 as f64)),
            P::I16 => self.packed_each::<2>(n, what, |a| each(i16::from_le_bytes(a) as f64)),
            P::U16 => self.packed_each::<2>(n, what, |a| each(u16::from_le_bytes(a) as f64)),
            P::I32 => self.packed_each::<4>(n, what, |a| each(i32::from_le_bytes(a) as f64)),
            P::U32 => self.packed_each::<4>(n, what, |a| each(u32::from_le_bytes(a) as f64)),
            P::I64 => self.packed_each::<8>(n, what, |a| each(i64::from_le_bytes(a) as f64)),
            P::U64 => self.packed_each::<8>(n, what, |a| each(u64::from_le_bytes(a) as f64)),
            P::F32 => self.packed_each::<4>(n, what, |a| each(f32::from_le_bytes(a) as f64)),
            P::F64 => self.packed_each::<8>(n, what, |a| each(f64::from_le_bytes(a))),
            P::String | P::WString | P::Time | P::Duration => {
                Err(format!("{what}: {p:?} is not a number"))
            }
        }
    }
}

/// Primitives that decode to one number each.
pub(crate) fn is_number(p: Primitive) -> bool {
    !matches!(
        p,
        Primitive::String | Primitive::WString | Primitive::Time | Primitive::Duration
    )
}

pub(crate) fn lookup<'s>(schema: &'s Schema, name: &str) -> Result<&'s MsgDef, String> {
    schema
        .types
        .get(name)
        .ok_or_else(|| format!("type {name} is not in the schema"))
}

/// The fewest bytes one element can take (strings: the length word + NUL).
fn primitive_min_size(p: Primitive) -> usize {
    use Primitive as P;
    match p {
        P::Bool | P::Byte | P::Char | P::I8 | P::U8 => 1,
        P::I16 | P::U16 => 2,
        P::I32 | P::U32 | P::F32 | P::WString => 4,
        P::String => 5,
        P::I64 | P::U64 | P::F64 | P::Time | P::Duration => 8,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn def(name: &str, fields: Vec<FieldDef>) -> MsgDef {
        MsgDef {
            name: name.into(),
            fields,
            constants: vec![],
        }
    }
    fn field(name: &str, p: Primitive, array: ArrayKind) -> FieldDef {
        FieldDef {
            name: name.into(),
            base: BaseType::Primitive(p),
            string_bound: None,
            array,
        }
    }
    fn schema(fields: Vec<FieldDef>) -> Schema {
        let mut s = Schema {
            root: "t/msg/T".into(),
            ..Default::default()
        };
        s.types.insert("t/msg/T".into(), def("t/msg/T", fields));
        s
    }

    #[test]
    fn alignment_strings_and_sequences() {
        let s = schema(vec![
            field("a", Primitive::U8, ArrayKind::Single),
            field("b", Primitive::F64, ArrayKind::Single),
            field("s", Primitive::String, ArrayKind::Single),
            field("v", Primitive::I16, ArrayKind::Unbounded),
        ]);
        let mut d = vec![0, 1, 0, 0, 7];
        d.extend([0; 7]);
        d.extend(1.5f64.to_le_bytes());
        d.extend(3u32.to_le_bytes());
        d.extend(b"hi\0");
        d.push(0); // align to 4 for the count
        d.extend(2u32.to_le_bytes());
        d.extend(5i16.to_le_bytes());
        d.extend((-1i16).to_le_bytes());
        let v = decode(&s, &d).unwrap();
        assert_eq!(
            v.to_canonical_json(),
            r#"{"a":7,"b":1.5,"s":"hi","v":[5,-1]}"#
        );
        // Big endian of the same.
        let mut be = vec![0, 0, 0, 0, 7];
        be.extend([0; 7]);
        be.extend(1.5f64.to_be_bytes());
        be.extend(3u32.to_be_bytes());
        be.extend(b"hi\0\0");
        be.extend(2u32.to_be_bytes());
        be.extend(5i16.to_be_bytes());
        be.extend((-1i16).to_be_bytes());
        assert_eq!(decode(&s, &be).unwrap(), v);
        // Cut anywhere: an error, never a panic.
        for cut in 0..d.len() {
            assert!(decode(&s, &d[..cut]).is_err(), "cut {cut}");
        }
        // Up to 3 padding bytes are fine, 4 are not.
        let mut padded = d.clone();
        padded.extend([0; 3]);
        assert!(decode(&s, &padded).is_ok());
        padded.push(0);
        assert!(decode(&s, &padded)
            .unwrap_err()
            .contains("left after the last field"));
    }

    #[test]
    fn rejects_xcdr2_and_huge_counts() {
        let s = schema(vec![field("v", Primitive::F64, ArrayKind::Unbounded)]);
        let e = decode(&s, &[0, 7, 0, 0, 0, 0, 0, 0]).unwrap_err();
        assert!(e.contains("XCDR2"), "{e}");
        let mut d = vec![0, 1, 0, 0];
        d.extend(u32::MAX.to_le_bytes());
        let e = decode(&s, &d).unwrap_err();
        assert!(e.contains("sequence of 4294967295"), "{e}");
        let b = schema(vec![field("v", Primitive::U8, ArrayKind::Bounded(2))]);
        let mut d = vec![0, 1, 0, 0];
        d.extend(3u32.to_le_bytes());
        d.extend([1, 2, 3]);
        assert!(decode(&b, &d).unwrap_err().contains("exceeds bound 2"));
    }

    #[test]
    fn empty_struct_has_placeholder_byte() {
        let s = schema(vec![]);
        let v = decode(&s, &[0, 1, 0, 0, 0]).unwrap();
        assert_eq!(
            v.to_canonical_json(),
            format!("{{\"{EMPTY_STRUCT_FIELD}\":0}}")
        );
    }
}
