//! A small reader for MATLAB Level 5 `.mat` files (the format of the LASA dataset).
//!
//! Supports what MATLAB writes for numeric arrays, char arrays, cells and structs,
//! including zlib-compressed elements (`miCOMPRESSED`, MATLAB 7+ default). Sparse and
//! object arrays are rejected with an error. Format reference: "MAT-File Format",
//! MathWorks, R2013a, chapter 1 ("Level 5 MAT-File Format").
//!
//! Every error names the file and the byte offset where reading failed.
//!
//! Whatever its headers claim, a file cannot make the reader build more than
//! [`memory_budget`] bytes (a small multiple of the file's real length), nest deeper than
//! [`MAX_DEPTH`] or declare more elements than its remaining bytes can hold: sizes are
//! checked against those limits before anything is allocated.

use std::cell::Cell;
use std::path::{Path, PathBuf};

/// An error while reading a `.mat` file, naming the file and where it went wrong.
#[derive(Debug, thiserror::Error)]
pub enum MatError {
    #[error("{path}: cannot read file: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a MATLAB 5 MAT-file: {reason}")]
    NotMat5 { path: PathBuf, reason: String },
    #[error(
        "{path}: file is truncated: {what} at byte {offset} needs {needed} bytes, {available} left"
    )]
    Truncated {
        path: PathBuf,
        what: String,
        offset: usize,
        needed: usize,
        available: usize,
    },
    #[error("{path}: malformed data at byte {offset}: {reason}")]
    Malformed {
        path: PathBuf,
        offset: usize,
        reason: String,
    },
    #[error("{path}: at byte {offset}: {what} exceeds the reader's limit ({limit})")]
    Limit {
        path: PathBuf,
        offset: usize,
        what: String,
        limit: String,
    },
}

/// A value stored in a MAT-file.
#[derive(Debug, Clone, PartialEq)]
pub enum MatValue {
    /// A real numeric array (any MATLAB numeric class), converted to f64, column-major.
    Numeric { dims: Vec<usize>, data: Vec<f64> },
    /// A char array.
    Char { dims: Vec<usize>, text: String },
    /// A cell array, column-major.
    Cell {
        dims: Vec<usize>,
        items: Vec<MatValue>,
    },
    /// A struct array: `elements[i]` holds the field values of element `i`, in the order
    /// of `field_names`.
    Struct {
        dims: Vec<usize>,
        field_names: Vec<String>,
        elements: Vec<Vec<MatValue>>,
    },
}

impl MatValue {
    /// The value of field `name` of struct element `index`, if this is a struct.
    pub fn field(&self, index: usize, name: &str) -> Option<&MatValue> {
        match self {
            MatValue::Struct {
                field_names,
                elements,
                ..
            } => {
                let column = field_names.iter().position(|f| f == name)?;
                elements.get(index)?.get(column)
            }
            _ => None,
        }
    }

    /// A short description of the value's kind and size, for error messages.
    pub fn describe(&self) -> String {
        let (kind, dims) = match self {
            MatValue::Numeric { dims, .. } => ("numeric", dims),
            MatValue::Char { dims, .. } => ("char", dims),
            MatValue::Cell { dims, .. } => ("cell", dims),
            MatValue::Struct { dims, .. } => ("struct", dims),
        };
        let size: Vec<String> = dims.iter().map(|d| d.to_string()).collect();
        format!("{} {kind}", size.join("x"))
    }
}

/// A named top-level variable of a MAT-file.
#[derive(Debug, Clone, PartialEq)]
pub struct MatVariable {
    pub name: String,
    pub value: MatValue,
}

/// Reads every top-level variable of the MAT-file at `path`.
pub fn read_mat_file(path: &Path) -> Result<Vec<MatVariable>, MatError> {
    let bytes = std::fs::read(path).map_err(|source| MatError::Io {
        path: path.to_owned(),
        source,
    })?;
    parse_mat(&bytes, path)
}

// Data types of data element tags (MAT-File Format, table 1-1).
const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;
const MI_UTF8: u32 = 16;
const MI_UTF16: u32 = 17;

// Array classes (MAT-File Format, table 1-3).
const MX_CELL: u8 = 1;
const MX_STRUCT: u8 = 2;
const MX_OBJECT: u8 = 3;
const MX_CHAR: u8 = 4;
const MX_SPARSE: u8 = 5;

const HEADER_LEN: usize = 128;
/// Deepest nesting of cells and structs a file may have (LASA files nest 3 deep).
pub const MAX_DEPTH: usize = 32;
/// What one parsed value costs besides its data, bytes (the enum, its dims and a margin).
const VALUE_COST: usize = 96;
/// The budget never exceeds this, whatever the file's length, bytes.
const MAX_BUDGET: usize = 256 << 20;

/// The bytes a file of `file_len` bytes may make the reader hold at once (inflated
/// buffers, converted numbers, parsed values): 64 times its length plus 16 MiB, at most
/// 256 MiB. zlib's best ratio is about 1000:1, so a bomb hits the limit; loading a
/// shipped LASA file allocates at most 3.4 times its length at peak (measured by
/// `tests/robustness.rs`).
pub fn memory_budget(file_len: usize) -> usize {
    file_len
        .saturating_mul(64)
        .saturating_add(16 << 20)
        .min(MAX_BUDGET)
}

/// The bytes left of a parse's [`memory_budget`].
struct Budget {
    left: Cell<usize>,
    total: usize,
}

impl Budget {
    fn new(total: usize) -> Self {
        Self {
            left: Cell::new(total),
            total,
        }
    }
}

/// Parses MAT-file bytes; `path` is only used in error messages.
pub fn parse_mat(bytes: &[u8], path: &Path) -> Result<Vec<MatVariable>, MatError> {
    if bytes.len() < HEADER_LEN {
        return Err(MatError::Truncated {
            path: path.to_owned(),
            what: "the 128-byte header".into(),
            offset: 0,
            needed: HEADER_LEN,
            available: bytes.len(),
        });
    }
    if bytes[0..4].contains(&0) {
        return Err(MatError::NotMat5 {
            path: path.to_owned(),
            reason: "the header starts with zero bytes (MATLAB 4 or not a MAT-file)".into(),
        });
    }
    let little_endian = match &bytes[126..128] {
        b"IM" => true,
        b"MI" => false,
        other => {
            return Err(MatError::NotMat5 {
                path: path.to_owned(),
                reason: format!("endian indicator is {other:?}, expected \"IM\" or \"MI\""),
            });
        }
    };
    // The version word before the endian indicator is 0x0100, written in the file's order.
    let version = if little_endian {
        u16::from_le_bytes([bytes[124], bytes[125]])
    } else {
        u16::from_be_bytes([bytes[124], bytes[125]])
    };
    if version != 0x0100 {
        return Err(MatError::NotMat5 {
            path: path.to_owned(),
            reason: format!("header version is {version:#06x}, expected 0x0100"),
        });
    }
    let budget = Budget::new(memory_budget(bytes.len()));
    let top = Reader {
        bytes,
        base: 0,
        little_endian,
        path,
        context: None,
        budget: &budget,
    };
    let mut variables = Vec::new();
    let mut offset = HEADER_LEN;
    while offset < bytes.len() {
        // Files may end with alignment padding.
        if bytes.len() - offset < 8 && bytes[offset..].iter().all(|&b| b == 0) {
            break;
        }
        let tag = top.tag(offset, "a variable's tag")?;
        let payload = top.payload(&tag, "a variable")?;
        match tag.data_type {
            MI_COMPRESSED => {
                let inflated = inflate_within(payload, budget.left.get()).map_err(|e| match e {
                    Inflate::TooLarge => {
                        top.limit(offset, "the compressed variable's inflated size".into())
                    }
                    Inflate::Corrupt(reason) => MatError::Malformed {
                        path: path.to_owned(),
                        offset,
                        reason: format!("compressed variable does not inflate: {reason}"),
                    },
                })?;
                top.charge(
                    offset,
                    inflated.len(),
                    "the compressed variable's inflated size",
                )?;
                let inner = Reader {
                    bytes: &inflated,
                    base: tag.data_offset,
                    little_endian,
                    path,
                    context: Some(offset),
                    budget: &budget,
                };
                let inner_tag = inner.tag(0, "a compressed variable's tag")?;
                if inner_tag.data_type != MI_MATRIX {
                    return Err(inner.malformed(
                        0,
                        format!(
                            "compressed element holds type {}, expected miMATRIX",
                            inner_tag.data_type
                        ),
                    ));
                }
                variables.push(inner.variable(&inner_tag)?);
                // The inflated buffer is freed; the parsed values keep their charge.
                budget.left.set(budget.left.get() + inflated.len());
                // Compressed elements are not padded.
                offset = tag.data_offset + tag.size;
            }
            MI_MATRIX => {
                variables.push(top.variable(&tag)?);
                offset = tag.end_aligned();
            }
            other => {
                return Err(top.malformed(
                    offset,
                    format!("top-level element of type {other}, expected miMATRIX"),
                ));
            }
        }
    }
    Ok(variables)
}

/// Why a compressed element did not inflate.
enum Inflate {
    TooLarge,
    Corrupt(String),
}

/// Inflates zlib `payload` if it inflates to at most `limit` bytes. The size is counted
/// first through a 64 kB buffer, so the result is allocated once, at its exact size.
fn inflate_within(payload: &[u8], limit: usize) -> Result<Vec<u8>, Inflate> {
    use miniz_oxide::inflate::stream::{InflateState, inflate};
    use miniz_oxide::{DataFormat, MZFlush, MZStatus};
    let mut state = InflateState::new_boxed(DataFormat::Zlib);
    let mut chunk = vec![0u8; 1 << 16];
    let mut input = payload;
    let mut total = 0usize;
    loop {
        let step = inflate(&mut state, input, &mut chunk, MZFlush::None);
        input = &input[step.bytes_consumed.min(input.len())..];
        total += step.bytes_written;
        if total > limit {
            return Err(Inflate::TooLarge);
        }
        match step.status {
            Ok(MZStatus::StreamEnd) => break,
            Ok(_) | Err(miniz_oxide::MZError::Buf)
                if step.bytes_consumed > 0 || step.bytes_written > 0 => {}
            Ok(_) | Err(miniz_oxide::MZError::Buf) => {
                return Err(Inflate::Corrupt("the stream ends early".into()));
            }
            Err(e) => return Err(Inflate::Corrupt(format!("{e:?}"))),
        }
    }
    let mut out = vec![0u8; total];
    match miniz_oxide::inflate::decompress_slice_iter_to_slice(
        &mut out,
        std::iter::once(payload),
        true,
        false,
    ) {
        Ok(n) if n == total => Ok(out),
        Ok(n) => Err(Inflate::Corrupt(format!(
            "inflates to {n} bytes, then to {total}"
        ))),
        Err(status) => Err(Inflate::Corrupt(format!("{status:?}"))),
    }
}

/// One data element tag: its type, payload size and where the payload starts.
#[derive(Debug, Clone, Copy)]
struct Tag {
    data_type: u32,
    size: usize,
    data_offset: usize,
    small: bool,
}

impl Tag {
    /// The offset just past this element, padded to 8 bytes.
    fn end_aligned(&self) -> usize {
        if self.small {
            self.data_offset + 4
        } else {
            self.data_offset + self.size.div_ceil(8) * 8
        }
    }
}

/// The sub-elements a miMATRIX element opens with, read by `Reader::array_header`.
struct ArrayHeader {
    /// The array class (`MX_CELL`, `MX_STRUCT`, ...).
    class: u8,
    complex: bool,
    /// Where the array flags are, for errors.
    flags_offset: usize,
    dims: Vec<usize>,
    /// The number of elements, the product of `dims`.
    count: usize,
    name: String,
    /// Just after the name.
    cursor: usize,
}

/// Reads elements from one buffer: the file itself, or an inflated compressed element.
struct Reader<'a> {
    bytes: &'a [u8],
    /// Where `bytes` starts in the file, for messages (inflated buffers: the element).
    base: usize,
    little_endian: bool,
    path: &'a Path,
    /// For an inflated buffer, the file offset of its compressed element.
    context: Option<usize>,
    /// What the parse may still allocate.
    budget: &'a Budget,
}

impl<'a> Reader<'a> {
    fn location(&self, offset: usize) -> usize {
        match self.context {
            None => offset,
            Some(_) => self.base + offset,
        }
    }

    fn malformed(&self, offset: usize, reason: String) -> MatError {
        let reason = match self.context {
            None => reason,
            Some(element) => {
                format!("{reason} (byte {offset} of the compressed variable at byte {element})")
            }
        };
        MatError::Malformed {
            path: self.path.to_owned(),
            offset: self.location(offset),
            reason,
        }
    }

    fn limit(&self, offset: usize, what: String) -> MatError {
        MatError::Limit {
            path: self.path.to_owned(),
            offset: self.location(offset),
            what: match self.context {
                None => what,
                Some(element) => format!("{what} in the compressed variable at byte {element}"),
            },
            limit: format!(
                "{} MiB for this file, from its length",
                self.budget.total >> 20
            ),
        }
    }

    /// Takes `bytes` from the budget before they are allocated.
    fn charge(&self, offset: usize, bytes: usize, what: &str) -> Result<(), MatError> {
        let left = self.budget.left.get();
        if bytes > left {
            return Err(self.limit(offset, format!("{what} ({bytes} bytes)")));
        }
        self.budget.left.set(left - bytes);
        Ok(())
    }

    /// Charges `count` values of `each` bytes, checked for overflow.
    fn charge_values(
        &self,
        offset: usize,
        count: usize,
        each: usize,
        what: &str,
    ) -> Result<(), MatError> {
        let bytes = count
            .checked_mul(each)
            .ok_or_else(|| self.limit(offset, format!("{what} ({count} values)")))?;
        self.charge(offset, bytes, what)
    }

    fn slice(&self, offset: usize, len: usize, what: &str) -> Result<&'a [u8], MatError> {
        let available = self.bytes.len().saturating_sub(offset);
        if len > available {
            return Err(MatError::Truncated {
                path: self.path.to_owned(),
                what: match self.context {
                    None => what.to_owned(),
                    Some(element) => format!("{what} in the compressed variable at byte {element}"),
                },
                offset: self.location(offset),
                needed: len,
                available,
            });
        }
        Ok(&self.bytes[offset..offset + len])
    }

    fn u32_at(&self, offset: usize, what: &str) -> Result<u32, MatError> {
        let b = self.slice(offset, 4, what)?;
        let arr = [b[0], b[1], b[2], b[3]];
        Ok(if self.little_endian {
            u32::from_le_bytes(arr)
        } else {
            u32::from_be_bytes(arr)
        })
    }

    fn tag(&self, offset: usize, what: &str) -> Result<Tag, MatError> {
        let first = self.u32_at(offset, what)?;
        let small_size = first >> 16;
        if small_size != 0 {
            // Small data element: size in the upper 16 bits, data in the next 4 bytes.
            if small_size > 4 {
                return Err(self.malformed(
                    offset,
                    format!("small data element claims {small_size} bytes (at most 4)"),
                ));
            }
            self.slice(offset + 4, 4, what)?;
            return Ok(Tag {
                data_type: first & 0xffff,
                size: small_size as usize,
                data_offset: offset + 4,
                small: true,
            });
        }
        let size = self.u32_at(offset + 4, what)? as usize;
        Ok(Tag {
            data_type: first,
            size,
            data_offset: offset + 8,
            small: false,
        })
    }

    fn payload(&self, tag: &Tag, what: &str) -> Result<&'a [u8], MatError> {
        self.slice(tag.data_offset, tag.size, what)
    }

    /// Reads a numeric subelement of any type as f64 values.
    fn numbers(&self, tag: &Tag, what: &str) -> Result<Vec<f64>, MatError> {
        let data = self.payload(tag, what)?;
        let width = match tag.data_type {
            MI_INT8 | MI_UINT8 | MI_UTF8 => 1,
            MI_INT16 | MI_UINT16 | MI_UTF16 => 2,
            MI_INT32 | MI_UINT32 | MI_SINGLE => 4,
            _ => 8,
        };
        self.charge_values(tag.data_offset, data.len() / width, 8, what)?;
        let le = self.little_endian;
        macro_rules! convert {
            ($t:ty, $n:expr) => {{
                if data.len() % $n != 0 {
                    return Err(self.malformed(
                        tag.data_offset,
                        format!(
                            "{what}: {} bytes is not a whole number of {}-byte values",
                            data.len(),
                            $n
                        ),
                    ));
                }
                data.chunks_exact($n)
                    .map(|c| {
                        let arr: [u8; $n] = c.try_into().expect("chunk has exact size");
                        (if le {
                            <$t>::from_le_bytes(arr)
                        } else {
                            <$t>::from_be_bytes(arr)
                        }) as f64
                    })
                    .collect()
            }};
        }
        Ok(match tag.data_type {
            MI_INT8 => data.iter().map(|&b| b as i8 as f64).collect(),
            MI_UINT8 | MI_UTF8 => data.iter().map(|&b| b as f64).collect(),
            MI_INT16 => convert!(i16, 2),
            MI_UINT16 | MI_UTF16 => convert!(u16, 2),
            MI_INT32 => convert!(i32, 4),
            MI_UINT32 => convert!(u32, 4),
            MI_SINGLE => convert!(f32, 4),
            MI_DOUBLE => convert!(f64, 8),
            MI_INT64 => convert!(i64, 8),
            MI_UINT64 => convert!(u64, 8),
            other => {
                return Err(self.malformed(
                    tag.data_offset,
                    format!("{what}: data type {other} is not numeric"),
                ));
            }
        })
    }

    /// Reads a named miMATRIX element (a top-level variable).
    fn variable(&self, tag: &Tag) -> Result<MatVariable, MatError> {
        let (name, value) = self.matrix(tag, 0)?;
        Ok(MatVariable { name, value })
    }

    /// Reads one miMATRIX element at nesting `depth`: its name and value.
    fn matrix(&self, tag: &Tag, depth: usize) -> Result<(String, MatValue), MatError> {
        let end = tag.data_offset + tag.size;
        self.slice(tag.data_offset, tag.size, "an array")?;
        if depth > MAX_DEPTH {
            return Err(self.limit(
                tag.data_offset,
                format!("cells and structs nested {depth} deep"),
            ));
        }
        self.charge(tag.data_offset, VALUE_COST, "an array")?;
        if tag.size == 0 {
            // An empty element, as MATLAB writes for empty cells.
            return Ok((
                String::new(),
                MatValue::Numeric {
                    dims: vec![0, 0],
                    data: vec![],
                },
            ));
        }
        let ArrayHeader {
            class,
            complex,
            flags_offset,
            dims,
            count,
            name,
            mut cursor,
        } = self.array_header(tag)?;
        let value = match class {
            MX_CELL => {
                let (items, after) = self.cell_items(cursor, end, count, depth)?;
                cursor = after;
                MatValue::Cell { dims, items }
            }
            MX_STRUCT => {
                let (field_names, elements, after) =
                    self.struct_elements(cursor, end, count, depth)?;
                cursor = after;
                MatValue::Struct {
                    dims,
                    field_names,
                    elements,
                }
            }
            MX_CHAR => MatValue::Char {
                dims,
                text: self.char_text(cursor)?,
            },
            MX_SPARSE => {
                return Err(self.malformed(
                    tag.data_offset,
                    format!("variable '{name}' is a sparse array, which is not supported"),
                ));
            }
            MX_OBJECT => {
                return Err(self.malformed(
                    tag.data_offset,
                    format!("variable '{name}' is a MATLAB object, which is not supported"),
                ));
            }
            6..=15 => {
                let real_tag = self.tag(cursor, "numeric data")?;
                let data = self.numbers(&real_tag, "numeric data")?;
                if data.len() != count {
                    return Err(self.malformed(
                        real_tag.data_offset,
                        format!(
                            "array '{name}' has {} values for dimensions {:?}",
                            data.len(),
                            dims
                        ),
                    ));
                }
                if complex {
                    return Err(self.malformed(
                        tag.data_offset,
                        format!("array '{name}' is complex, which is not supported"),
                    ));
                }
                MatValue::Numeric { dims, data }
            }
            other => {
                return Err(self.malformed(flags_offset, format!("unknown array class {other}")));
            }
        };
        if cursor > end.max(tag.end_aligned()) {
            return Err(self.malformed(
                tag.data_offset,
                format!("array '{name}' overruns its element"),
            ));
        }
        Ok((name, value))
    }

    /// The sub-elements every miMATRIX element opens with: array flags, dimensions, name.
    fn array_header(&self, tag: &Tag) -> Result<ArrayHeader, MatError> {
        let mut cursor = tag.data_offset;
        let flags_tag = self.tag(cursor, "array flags")?;
        let flags = self.u32_at(flags_tag.data_offset, "array flags")?;
        cursor = flags_tag.end_aligned();

        let dims_tag = self.tag(cursor, "array dimensions")?;
        let dims: Vec<usize> = self
            .numbers(&dims_tag, "array dimensions")?
            .into_iter()
            .map(|d| d.max(0.0) as usize)
            .collect();
        cursor = dims_tag.end_aligned();
        let count = dims
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| self.malformed(dims_tag.data_offset, "dimensions overflow".into()))?;

        let name_tag = self.tag(cursor, "array name")?;
        let name = String::from_utf8_lossy(self.payload(&name_tag, "array name")?).into_owned();
        Ok(ArrayHeader {
            class: (flags & 0xff) as u8,
            complex: flags & 0x0800 != 0,
            flags_offset: flags_tag.data_offset,
            dims,
            count,
            name,
            cursor: name_tag.end_aligned(),
        })
    }

    /// The `count` items of a cell array from `cursor` (its element ends at `end`), and
    /// the cursor after them.
    fn cell_items(
        &self,
        mut cursor: usize,
        end: usize,
        count: usize,
        depth: usize,
    ) -> Result<(Vec<MatValue>, usize), MatError> {
        // Every item has at least an 8-byte tag inside this element.
        self.fits(cursor, end, count, 1, "cell items")?;
        let mut items = Vec::with_capacity(count);
        for _ in 0..count {
            let item_tag = self.tag(cursor, "a cell item")?;
            self.expect_matrix(&item_tag, cursor, "a cell item")?;
            items.push(self.matrix(&item_tag, depth + 1)?.1);
            cursor = item_tag.end_aligned();
        }
        Ok((items, cursor))
    }

    /// The field names and the `count` elements of a struct array from `cursor` (its
    /// element ends at `end`), and the cursor after them.
    #[expect(
        clippy::type_complexity,
        reason = "a (names, elements, cursor) triple read in one pass"
    )]
    fn struct_elements(
        &self,
        mut cursor: usize,
        end: usize,
        count: usize,
        depth: usize,
    ) -> Result<(Vec<String>, Vec<Vec<MatValue>>, usize), MatError> {
        let len_tag = self.tag(cursor, "struct field-name length")?;
        let name_len = self.u32_at(len_tag.data_offset, "struct field-name length")? as usize;
        cursor = len_tag.end_aligned();
        let names_tag = self.tag(cursor, "struct field names")?;
        let raw = self.payload(&names_tag, "struct field names")?;
        if name_len == 0 && !raw.is_empty() {
            return Err(self.malformed(cursor, "struct field-name length is 0".into()));
        }
        let field_names: Vec<String> = if name_len == 0 {
            vec![]
        } else {
            raw.chunks(name_len)
                .map(|c| {
                    let end = c.iter().position(|&b| b == 0).unwrap_or(c.len());
                    String::from_utf8_lossy(&c[..end]).into_owned()
                })
                .collect()
        };
        cursor = names_tag.end_aligned();
        self.fits(cursor, end, count, field_names.len(), "struct fields")?;
        // An element without fields still costs its (empty) field list.
        self.charge_values(cursor, count, 24, "struct elements")?;
        let mut elements = Vec::with_capacity(count);
        for _ in 0..count {
            let mut fields = Vec::with_capacity(field_names.len());
            for field in &field_names {
                let what = format!("struct field '{field}'");
                let field_tag = self.tag(cursor, &what)?;
                self.expect_matrix(&field_tag, cursor, &what)?;
                fields.push(self.matrix(&field_tag, depth + 1)?.1);
                cursor = field_tag.end_aligned();
            }
            elements.push(fields);
        }
        Ok((field_names, elements, cursor))
    }

    /// The text of a char array whose data starts at `cursor` (UTF-8 or UTF-16 codes).
    fn char_text(&self, cursor: usize) -> Result<String, MatError> {
        let data_tag = self.tag(cursor, "char data")?;
        let codes = self.numbers(&data_tag, "char data")?;
        Ok(
            if data_tag.data_type == MI_UTF8 || data_tag.data_type == MI_UINT8 {
                let raw: Vec<u8> = codes.iter().map(|&c| c as u8).collect();
                String::from_utf8_lossy(&raw).into_owned()
            } else {
                let units: Vec<u16> = codes.iter().map(|&c| c as u16).collect();
                String::from_utf16_lossy(&units)
            },
        )
    }

    /// Checks that `count` elements of `per_element` sub-elements, each at least an 8-byte
    /// tag, fit between `cursor` and `end`, before anything is allocated for them.
    fn fits(
        &self,
        cursor: usize,
        end: usize,
        count: usize,
        per_element: usize,
        what: &str,
    ) -> Result<(), MatError> {
        let needed = count
            .checked_mul(per_element)
            .and_then(|n| n.checked_mul(8));
        let available = end.saturating_sub(cursor);
        match needed {
            Some(needed) if needed <= available => Ok(()),
            _ => Err(self.malformed(
                cursor,
                format!(
                    "{count} elements of {per_element} {what} cannot fit in the {available} bytes left in the array"
                ),
            )),
        }
    }

    fn expect_matrix(&self, tag: &Tag, offset: usize, what: &str) -> Result<(), MatError> {
        if tag.data_type != MI_MATRIX {
            return Err(self.malformed(
                offset,
                format!("{what} has type {}, expected miMATRIX", tag.data_type),
            ));
        }
        Ok(())
    }
}

/// A minimal Level 5 writer (uncompressed, little-endian, f64 numerics), used by tests to
/// build files with known contents and known defects.
pub mod test_writer {
    use super::*;

    fn element(out: &mut Vec<u8>, data_type: u32, payload: &[u8]) {
        out.extend_from_slice(&data_type.to_le_bytes());
        out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        out.extend_from_slice(payload);
        while !out.len().is_multiple_of(8) {
            out.push(0);
        }
    }

    fn matrix(name: &str, value: &MatValue) -> Vec<u8> {
        let mut body = Vec::new();
        let (class, dims) = match value {
            MatValue::Numeric { dims, .. } => (6u32, dims),
            MatValue::Char { dims, .. } => (MX_CHAR as u32, dims),
            MatValue::Cell { dims, .. } => (MX_CELL as u32, dims),
            MatValue::Struct { dims, .. } => (MX_STRUCT as u32, dims),
        };
        let mut flags = Vec::new();
        flags.extend_from_slice(&class.to_le_bytes());
        flags.extend_from_slice(&0u32.to_le_bytes());
        element(&mut body, MI_UINT32, &flags);
        let dim_bytes: Vec<u8> = dims
            .iter()
            .flat_map(|&d| (d as i32).to_le_bytes())
            .collect();
        element(&mut body, MI_INT32, &dim_bytes);
        element(&mut body, MI_INT8, name.as_bytes());
        match value {
            MatValue::Numeric { data, .. } => {
                let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
                element(&mut body, MI_DOUBLE, &bytes);
            }
            MatValue::Char { text, .. } => {
                let bytes: Vec<u8> = text.encode_utf16().flat_map(|u| u.to_le_bytes()).collect();
                element(&mut body, MI_UINT16, &bytes);
            }
            MatValue::Cell { items, .. } => {
                for item in items {
                    body.extend_from_slice(&matrix("", item));
                }
            }
            MatValue::Struct {
                field_names,
                elements,
                ..
            } => {
                let len = 32usize;
                element(&mut body, MI_INT32, &(len as i32).to_le_bytes());
                let mut names = Vec::new();
                for f in field_names {
                    let mut padded = f.as_bytes().to_vec();
                    padded.resize(len, 0);
                    names.extend_from_slice(&padded);
                }
                element(&mut body, MI_INT8, &names);
                for fields in elements {
                    for f in fields {
                        body.extend_from_slice(&matrix("", f));
                    }
                }
            }
        }
        let mut out = Vec::new();
        element(&mut out, MI_MATRIX, &body);
        out
    }

    /// One data element: tag (`data_type`, length) and `payload`, padded to 8 bytes.
    pub fn tagged(data_type: u32, payload: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        element(&mut out, data_type, payload);
        out
    }

    /// An `miMATRIX` element named `name` of array class `class` with dimensions `dims`
    /// as written (any values, to build files whose headers lie), followed by `rest`.
    pub fn raw_array(class: u32, dims: &[i32], name: &str, rest: &[u8]) -> Vec<u8> {
        let mut body = tagged(
            MI_UINT32,
            &[class.to_le_bytes(), 0u32.to_le_bytes()].concat(),
        );
        let dim_bytes: Vec<u8> = dims.iter().flat_map(|d| d.to_le_bytes()).collect();
        body.extend(tagged(MI_INT32, &dim_bytes));
        body.extend(tagged(MI_INT8, name.as_bytes()));
        body.extend_from_slice(rest);
        tagged(MI_MATRIX, &body)
    }

    /// zlib-compresses `bytes` at the best ratio (the payload of an `miCOMPRESSED`
    /// element).
    pub fn zlib(bytes: &[u8]) -> Vec<u8> {
        miniz_oxide::deflate::compress_to_vec_zlib(bytes, 9)
    }

    /// Encodes `variables` as a complete MAT-file.
    pub fn encode(variables: &[(&str, MatValue)]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut text = b"MATLAB 5.0 MAT-file, written by impedance-lfd tests".to_vec();
        text.resize(116, b' ');
        out.extend_from_slice(&text);
        out.extend_from_slice(&[0u8; 8]);
        out.extend_from_slice(&0x0100u16.to_le_bytes());
        out.extend_from_slice(b"IM");
        for (name, value) in variables {
            out.extend_from_slice(&matrix(name, value));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::test_writer::encode;
    use super::*;

    fn numeric(rows: usize, cols: usize, data: Vec<f64>) -> MatValue {
        MatValue::Numeric {
            dims: vec![rows, cols],
            data,
        }
    }

    #[test]
    fn written_values_read_back_unchanged() {
        let strukt = MatValue::Struct {
            dims: vec![1, 1],
            field_names: vec!["a".into(), "label".into()],
            elements: vec![vec![
                numeric(2, 2, vec![1.0, -2.5, 3.25, 1e-300]),
                MatValue::Char {
                    dims: vec![1, 5],
                    text: "hello".into(),
                },
            ]],
        };
        let cell = MatValue::Cell {
            dims: vec![1, 2],
            items: vec![numeric(1, 1, vec![7.0]), strukt.clone()],
        };
        let bytes = encode(&[
            ("x", numeric(1, 3, vec![1.0, 2.0, 3.0])),
            ("c", cell.clone()),
        ]);
        let vars = parse_mat(&bytes, Path::new("mem.mat")).unwrap();
        assert_eq!(vars.len(), 2);
        assert_eq!(vars[0].name, "x");
        assert_eq!(vars[0].value, numeric(1, 3, vec![1.0, 2.0, 3.0]));
        assert_eq!(vars[1].name, "c");
        assert_eq!(vars[1].value, cell);
    }

    #[test]
    fn every_truncation_is_an_error_not_a_panic() {
        let bytes = encode(&[("x", numeric(2, 3, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))]);
        for len in 0..bytes.len() {
            let result = parse_mat(&bytes[..len], Path::new("cut.mat"));
            // A bare header is a valid file with no variables; any other cut fails.
            match result {
                Err(e) => assert!(e.to_string().starts_with("cut.mat: "), "{e}"),
                Ok(vars) => assert!(len == HEADER_LEN && vars.is_empty(), "cut at {len} parsed"),
            }
        }
    }

    #[test]
    fn garbage_header_is_rejected_with_the_file_name() {
        let mut bytes = vec![0u8; 200];
        bytes[..4].copy_from_slice(b"junk");
        let err = parse_mat(&bytes, Path::new("junk.mat")).unwrap_err();
        assert!(matches!(err, MatError::NotMat5 { .. }), "{err}");
        assert!(err.to_string().contains("junk.mat"));
    }

    #[test]
    fn corrupt_compressed_payload_is_an_error() {
        let mut bytes = encode(&[]);
        bytes.extend_from_slice(&MI_COMPRESSED.to_le_bytes());
        bytes.extend_from_slice(&8u32.to_le_bytes());
        bytes.extend_from_slice(&[0x78, 0x9c, 1, 2, 3, 4, 5, 6]);
        let err = parse_mat(&bytes, Path::new("z.mat")).unwrap_err();
        assert!(err.to_string().contains("does not inflate"), "{err}");
    }
}
