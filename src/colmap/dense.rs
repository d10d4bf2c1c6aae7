//! The dense workspace: `fused.ply` (binary little/big endian or ASCII PLY, properties found by
//! name), `fused.ply.vis` (which images see each fused point) and depth/normal maps
//! (`*.geometric.bin`, `*.photometric.bin`: ASCII header `W&H&C&`, then little-endian `f32`
//! planes). Hostile input gives an error, never a panic or an allocation beyond the file size.

use std::fmt;
use std::path::Path;

use crate::error::{Error, Result};

/// A vertex of a fused point cloud.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusedPoint {
    /// Position (`x`, `y`, `z`).
    pub xyz: [f64; 3],
    /// Normal (`nx`, `ny`, `nz`), when the file has one.
    pub normal: Option<[f64; 3]>,
    /// Colour (`red`, `green`, `blue`), when the file has one.
    pub rgb: Option<[u8; 3]>,
}

/// A depth or normal map as `patch_match_stereo` writes it.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Channels (1 for depth maps, 3 for normal maps).
    pub channels: usize,
    /// `width × height × channels` values, plane after plane, row-major within a plane:
    /// index = `c·W·H + row·W + col`.
    pub data: Vec<f32>,
}

impl DepthMap {
    /// The value at (`row`, `col`) of channel `channel`, if inside the map.
    pub fn get(&self, row: usize, col: usize, channel: usize) -> Option<f32> {
        if row >= self.height || col >= self.width || channel >= self.channels {
            return None;
        }
        let index = channel
            .checked_mul(self.width)?
            .checked_mul(self.height)?
            .checked_add(row.checked_mul(self.width)?)?
            .checked_add(col)?;
        self.data.get(index).copied()
    }
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// The vertex count of a PLY file (the ETH benchmark's "dense points": the `element vertex N`
/// of `fused.ply`'s header), without decoding the body. The header must parse and, for binary
/// files, the body must be long enough for the declared records (at their minimum size), so a
/// truncated cloud is refused rather than counted.
pub fn ply_vertex_count(path: &Path) -> Result<u64> {
    let bytes = read(path)?;
    let header = parse_header(path, &bytes)?;
    let Some(vertex) = header.elements.iter().find(|e| e.name == "vertex") else {
        return Err(Error::parse(path, "header", "no vertex element"));
    };
    if header.format != Format::Ascii {
        let need = header.elements.iter().try_fold(0u64, |sum, e| {
            e.count
                .checked_mul(e.min_binary_size() as u64)
                .and_then(|b| sum.checked_add(b))
        });
        let have = (bytes.len() - header.body_start.min(bytes.len())) as u64;
        if need.is_none_or(|need| need > have) {
            return Err(Error::parse(
                path,
                "body",
                format_args!(
                    "file truncated: {} vertices (and the other elements) need at least {} \
                     bytes, the body has {have}",
                    vertex.count,
                    need.map_or("more than 2^64".to_string(), |n| n.to_string())
                ),
            ));
        }
    }
    Ok(vertex.count)
}

/// Reads `fused.ply` (or any PLY with a `vertex` element holding `x y z`).
pub fn read_fused_ply(path: impl AsRef<Path>) -> Result<Vec<FusedPoint>> {
    let path = path.as_ref();
    parse_fused_ply(path, &read(path)?)
}

/// Reads `fused.ply.vis`; `expected_points` is the PLY's vertex count, which the file's count
/// must equal. Each entry lists image indices (positions in the dense model's image record
/// order, not image ids).
pub fn read_fused_vis(path: impl AsRef<Path>, expected_points: usize) -> Result<Vec<Vec<u32>>> {
    let path = path.as_ref();
    parse_fused_vis(path, &read(path)?, expected_points)
}

/// Reads a depth or normal map.
pub fn read_depth_map(path: impl AsRef<Path>) -> Result<DepthMap> {
    let path = path.as_ref();
    parse_depth_map(path, &read(path)?)
}

// ---------------------------------------------------------------------------------------------
// PLY

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    Ascii,
    BinaryLe,
    BinaryBe,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn from_name(name: &str) -> Option<Ty> {
        Some(match name {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }

    fn is_integer(self) -> bool {
        !matches!(self, Ty::F32 | Ty::F64)
    }

    /// Decodes one binary value (exactly `self.size()` bytes).
    fn decode(self, b: &[u8], big: bool) -> Option<f64> {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b.try_into().ok()?;
                if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            }};
        }
        Some(match self {
            Ty::I8 => f64::from(num!(i8, 1)),
            Ty::U8 => f64::from(num!(u8, 1)),
            Ty::I16 => f64::from(num!(i16, 2)),
            Ty::U16 => f64::from(num!(u16, 2)),
            Ty::I32 => f64::from(num!(i32, 4)),
            Ty::U32 => f64::from(num!(u32, 4)),
            Ty::F32 => f64::from(num!(f32, 4)),
            Ty::F64 => num!(f64, 8),
        })
    }

    /// Parses one ASCII value, checking the type's range for integers.
    fn parse(self, tok: &str) -> Option<f64> {
        fn int<T: std::str::FromStr + Into<f64>>(tok: &str) -> Option<f64> {
            tok.parse::<T>().ok().map(Into::into)
        }
        match self {
            Ty::I8 => int::<i8>(tok),
            Ty::U8 => int::<u8>(tok),
            Ty::I16 => int::<i16>(tok),
            Ty::U16 => int::<u16>(tok),
            Ty::I32 => int::<i32>(tok),
            Ty::U32 => int::<u32>(tok),
            Ty::F32 => tok.parse::<f32>().ok().map(f64::from),
            Ty::F64 => tok.parse::<f64>().ok(),
        }
    }
}

impl fmt::Display for Ty {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            Ty::I8 => "char",
            Ty::U8 => "uchar",
            Ty::I16 => "short",
            Ty::U16 => "ushort",
            Ty::I32 => "int",
            Ty::U32 => "uint",
            Ty::F32 => "float",
            Ty::F64 => "double",
        };
        f.write_str(name)
    }
}

#[derive(Clone, Debug)]
enum Prop {
    Scalar { name: String, ty: Ty },
    List { name: String, count: Ty, item: Ty },
}

impl Prop {
    fn name(&self) -> &str {
        match self {
            Prop::Scalar { name, .. } | Prop::List { name, .. } => name,
        }
    }
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Prop>,
}

impl Element {
    /// Bytes per record when there are no lists; a lower bound otherwise.
    fn min_binary_size(&self) -> usize {
        self.props
            .iter()
            .map(|p| match p {
                Prop::Scalar { ty, .. } => ty.size(),
                Prop::List { count, .. } => count.size(),
            })
            .sum()
    }
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    body_start: usize,
}

fn parse_header(file: &Path, bytes: &[u8]) -> Result<Header> {
    let err = |line: usize, reason: fmt::Arguments<'_>| {
        Error::parse(file, format_args!("header line {line}"), reason)
    };
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let rest = bytes.get(pos..).unwrap_or(&[]);
        let Some(len) = rest.iter().position(|&b| b == b'\n') else {
            return Err(err(
                line_no + 1,
                format_args!("file truncated: header has no end_header line"),
            ));
        };
        line_no += 1;
        let raw = rest.get(..len).unwrap_or(&[]);
        pos += len + 1;
        let text = std::str::from_utf8(raw)
            .map_err(|_| err(line_no, format_args!("header line is not ASCII text")))?
            .trim();
        let mut toks = text.split_ascii_whitespace();
        let keyword = toks.next().unwrap_or("");
        if line_no == 1 {
            if text != "ply" {
                return Err(err(
                    1,
                    format_args!("not a PLY file: first line is {text:?}, not \"ply\""),
                ));
            }
            continue;
        }
        match keyword {
            "" | "comment" | "obj_info" => {}
            "format" => {
                let f = match toks.next() {
                    Some("ascii") => Format::Ascii,
                    Some("binary_little_endian") => Format::BinaryLe,
                    Some("binary_big_endian") => Format::BinaryBe,
                    other => {
                        return Err(err(line_no, format_args!("unknown PLY format {other:?}")));
                    }
                };
                format = Some(f);
            }
            "element" => {
                let (Some(name), Some(count)) = (toks.next(), toks.next()) else {
                    return Err(err(
                        line_no,
                        format_args!("element line needs a name and a count"),
                    ));
                };
                let count = count.parse::<u64>().map_err(|_| {
                    err(
                        line_no,
                        format_args!("element {name}: count {count:?} is not a number"),
                    )
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            "property" => {
                let Some(element) = elements.last_mut() else {
                    return Err(err(line_no, format_args!("property before any element")));
                };
                let ty_name = toks.next().unwrap_or("");
                let ty = |n: &str| {
                    Ty::from_name(n)
                        .ok_or_else(|| err(line_no, format_args!("unknown property type {n:?}")))
                };
                let prop = if ty_name == "list" {
                    let count = ty(toks.next().unwrap_or(""))?;
                    let item = ty(toks.next().unwrap_or(""))?;
                    if !count.is_integer() {
                        return Err(err(
                            line_no,
                            format_args!("list count type {count} is not an integer type"),
                        ));
                    }
                    let name = toks.next().unwrap_or("").to_string();
                    Prop::List { name, count, item }
                } else {
                    let ty = ty(ty_name)?;
                    Prop::Scalar {
                        name: toks.next().unwrap_or("").to_string(),
                        ty,
                    }
                };
                if prop.name().is_empty() {
                    return Err(err(line_no, format_args!("property without a name")));
                }
                element.props.push(prop);
            }
            "end_header" => break,
            other => {
                return Err(err(
                    line_no,
                    format_args!("unknown header keyword {other:?}"),
                ));
            }
        }
    }
    let format = format.ok_or_else(|| Error::parse(file, "header", "no format line"))?;
    Ok(Header {
        format,
        elements,
        body_start: pos,
    })
}

/// Where the vertex properties we keep sit in a record.
struct VertexLayout {
    xyz: [usize; 3],
    normal: Option<[usize; 3]>,
    rgb: Option<[usize; 3]>,
}

fn vertex_layout(file: &Path, element: &Element) -> Result<VertexLayout> {
    let find = |name: &str| element.props.iter().position(|p| p.name() == name);
    let scalar = |name: &str, idx: usize| -> Result<usize> {
        match element.props.get(idx) {
            Some(Prop::Scalar { .. }) => Ok(idx),
            _ => Err(Error::parse(
                file,
                "header",
                format_args!("vertex property {name} is a list, not a number"),
            )),
        }
    };
    let group = |names: [&str; 3], required: bool| -> Result<Option<[usize; 3]>> {
        let found = names.map(find);
        if found.iter().all(Option::is_none) && !required {
            return Ok(None);
        }
        let mut out = [0usize; 3];
        for ((slot, name), idx) in out.iter_mut().zip(names).zip(found) {
            let Some(idx) = idx else {
                let have: Vec<&str> = element.props.iter().map(Prop::name).collect();
                return Err(Error::parse(
                    file,
                    "header",
                    format_args!(
                        "vertex element has no property {name} (needs {}; has {})",
                        names.join(" "),
                        have.join(" ")
                    ),
                ));
            };
            *slot = scalar(name, idx)?;
        }
        Ok(Some(out))
    };
    let xyz = group(["x", "y", "z"], true)?.unwrap_or([0, 0, 0]);
    let normal = group(["nx", "ny", "nz"], false)?;
    let rgb = group(["red", "green", "blue"], false)?;
    if let Some(idx) = rgb {
        for i in idx {
            if let Some(Prop::Scalar { name, ty }) = element.props.get(i) {
                if !ty.is_integer() {
                    return Err(Error::parse(
                        file,
                        "header",
                        format_args!("vertex property {name} has type {ty}, not an integer colour"),
                    ));
                }
            }
        }
    }
    // Coordinates of fewer than 4 bytes would let a tiny file decode to points 20 times its size
    // (SPEC.md §7): a fused cloud's are float or double (COLMAP writes float).
    for i in xyz {
        if let Some(Prop::Scalar { name, ty }) = element.props.get(i) {
            if ty.size() < 4 {
                return Err(Error::parse(
                    file,
                    "header",
                    format_args!(
                        "vertex property {name} has type {ty}: coordinates are float, double or a 4-byte integer"
                    ),
                ));
            }
        }
    }
    Ok(VertexLayout { xyz, normal, rgb })
}

/// The body: binary bytes or ASCII tokens, read record by record.
enum Body<'a> {
    Binary {
        data: &'a [u8],
        pos: usize,
        big: bool,
    },
    Ascii {
        toks: std::str::SplitAsciiWhitespace<'a>,
    },
}

impl Body<'_> {
    /// One scalar; `Err(reason)` when truncated or unparsable.
    fn scalar(&mut self, ty: Ty) -> std::result::Result<f64, String> {
        match self {
            Body::Binary { data, pos, big } => {
                let n = ty.size();
                let bytes = pos
                    .checked_add(n)
                    .and_then(|end| data.get(*pos..end))
                    .ok_or_else(|| {
                        format!(
                            "file truncated: a {ty} value needs {n} bytes at byte {pos}, the body \
                             has {}",
                            data.len()
                        )
                    })?;
                *pos += n;
                ty.decode(bytes, *big)
                    .ok_or_else(|| "undecodable value".to_string())
            }
            Body::Ascii { toks } => {
                let tok = toks
                    .next()
                    .ok_or_else(|| "file truncated: value missing".to_string())?;
                ty.parse(tok)
                    .ok_or_else(|| format!("cannot read {tok:?} as {ty}"))
            }
        }
    }

    /// Reads (and drops) one property value, list or scalar; returns the scalar value.
    fn prop(&mut self, prop: &Prop) -> std::result::Result<f64, String> {
        match prop {
            Prop::Scalar { ty, .. } => self.scalar(*ty),
            Prop::List { count, item, name } => {
                let n = self.scalar(*count)?;
                if n < 0.0 {
                    return Err(format!("list {name} has negative length {n}"));
                }
                // Each item consumes input, so a huge count fails at the end of the file.
                let n = n as u64;
                if let Body::Binary { data, pos, .. } = self {
                    let bytes = n.checked_mul(item.size() as u64);
                    let left = data.len().saturating_sub(*pos) as u64;
                    match bytes {
                        Some(b) if b <= left => {
                            *pos += b as usize;
                            return Ok(0.0);
                        }
                        _ => {
                            return Err(format!(
                                "file truncated: list {name} of {n} {item} values does not fit in \
                                 the {left} bytes left"
                            ))
                        }
                    }
                }
                for _ in 0..n {
                    self.scalar(*item)?;
                }
                Ok(0.0)
            }
        }
    }

    fn remaining_hint(&self) -> usize {
        match self {
            Body::Binary { data, pos, .. } => data.len().saturating_sub(*pos),
            Body::Ascii { .. } => 0,
        }
    }
}

/// Parses PLY bytes (`file` names them in errors).
pub fn parse_fused_ply(file: impl AsRef<Path>, bytes: &[u8]) -> Result<Vec<FusedPoint>> {
    let file = file.as_ref();
    let header = parse_header(file, bytes)?;
    let body_bytes = bytes.get(header.body_start..).unwrap_or(&[]);
    let mut body = match header.format {
        Format::Ascii => {
            let text = std::str::from_utf8(body_bytes).map_err(|e| {
                Error::parse(
                    file,
                    "body",
                    format_args!("ASCII PLY body is not text: {e}"),
                )
            })?;
            Body::Ascii {
                toks: text.split_ascii_whitespace(),
            }
        }
        Format::BinaryLe | Format::BinaryBe => Body::Binary {
            data: body_bytes,
            pos: 0,
            big: header.format == Format::BinaryBe,
        },
    };
    let Some(vertex_at) = header.elements.iter().position(|e| e.name == "vertex") else {
        return Err(Error::parse(file, "header", "no vertex element"));
    };
    // Skip the elements before the vertices (records without properties take no bytes).
    for e in header.elements.iter().take(vertex_at) {
        if e.props.is_empty() {
            continue;
        }
        for i in 0..e.count {
            for p in &e.props {
                body.prop(p)
                    .map_err(|reason| Error::parse(file, format_args!("{} {i}", e.name), reason))?;
            }
        }
    }
    let Some(vertex) = header.elements.get(vertex_at) else {
        return Err(Error::parse(file, "header", "no vertex element"));
    };
    let layout = vertex_layout(file, vertex)?;
    let record_min = vertex.min_binary_size().max(1);
    let cap = match body {
        Body::Binary { .. } => body.remaining_hint() / record_min,
        Body::Ascii { .. } => body_bytes.len() / (2 * vertex.props.len()).max(1),
    };
    if matches!(body, Body::Binary { .. }) && vertex.count > cap as u64 {
        return Err(Error::parse(
            file,
            "header",
            format_args!(
                "file truncated: element vertex {} needs at least {} bytes, the body has {}",
                vertex.count,
                (vertex.count as u128) * (record_min as u128),
                body.remaining_hint()
            ),
        ));
    }
    let mut out = Vec::with_capacity(usize::try_from(vertex.count).unwrap_or(usize::MAX).min(cap));
    let mut values = vec![0.0f64; vertex.props.len()];
    for i in 0..vertex.count {
        let rec = || format!("vertex {i}");
        for (slot, p) in values.iter_mut().zip(&vertex.props) {
            *slot = body.prop(p).map_err(|reason| {
                Error::parse(file, rec(), format_args!("{}: {reason}", p.name()))
            })?;
        }
        let get = |idx: usize| values.get(idx).copied().unwrap_or(0.0);
        let xyz = layout.xyz.map(get);
        if let Some(v) = xyz.iter().find(|v| !v.is_finite()) {
            return Err(Error::parse(
                file,
                rec(),
                format_args!("position {xyz:?} has a non-finite value {v}"),
            ));
        }
        let normal = layout.normal.map(|idx| idx.map(get));
        let rgb = match layout.rgb {
            None => None,
            Some(idx) => {
                let mut c = [0u8; 3];
                for (slot, i_prop) in c.iter_mut().zip(idx) {
                    let v = get(i_prop);
                    if !(0.0..=255.0).contains(&v) {
                        return Err(Error::parse(
                            file,
                            rec(),
                            format_args!("colour value {v} outside 0-255"),
                        ));
                    }
                    *slot = v as u8;
                }
                Some(c)
            }
        };
        out.push(FusedPoint { xyz, normal, rgb });
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// fused.ply.vis

/// Parses `fused.ply.vis` bytes (`file` names them in errors).
pub fn parse_fused_vis(
    file: impl AsRef<Path>,
    bytes: &[u8],
    expected_points: usize,
) -> Result<Vec<Vec<u32>>> {
    use super::bytes::{Reader, Rec};
    let file = file.as_ref();
    let mut r = Reader::new(file, bytes);
    let raw = r.u64(&Rec::HEADER, format_args!("the point count"))?;
    if raw != expected_points as u64 {
        return Err(Error::parse(
            file,
            "header",
            format_args!(
                "point count {raw} differs from the {expected_points} vertices of the PLY file"
            ),
        ));
    }
    let n = r.count(&Rec::HEADER, "point count", raw, 4)?;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let rec = Rec {
            kind: "point",
            index: i as u64,
            id: Some(i as u64),
            plain: false,
        };
        let raw = r.u32(&rec, format_args!("visible image count"))?;
        let m = r.count(&rec, "visible image count", raw.into(), 4)?;
        let mut list = Vec::with_capacity(m);
        for k in 0..m {
            list.push(r.u32(&rec, format_args!("image index {k}"))?);
        }
        out.push(list);
    }
    r.finish("point")?;
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Depth and normal maps

/// Parses depth/normal map bytes (`file` names them in errors).
pub fn parse_depth_map(file: impl AsRef<Path>, bytes: &[u8]) -> Result<DepthMap> {
    let file = file.as_ref();
    let bad = |reason: fmt::Arguments<'_>| Error::parse(file, "header", reason);
    let mut pos = 0usize;
    let mut dims = [0usize; 3];
    for (slot, name) in dims.iter_mut().zip(["width", "height", "channels"]) {
        // As C++ `>>`: optional whitespace, then digits, then the `&` separator.
        while bytes.get(pos).is_some_and(|b| b.is_ascii_whitespace()) {
            pos += 1;
        }
        let start = pos;
        while bytes.get(pos).is_some_and(u8::is_ascii_digit) && pos - start < 20 {
            pos += 1;
        }
        let digits = bytes.get(start..pos).unwrap_or(&[]);
        let text = std::str::from_utf8(digits).unwrap_or("");
        let value = text.parse::<usize>().map_err(|_| {
            bad(format_args!(
                "expected the {name} as digits at byte {start} (header is W&H&C&), found {:?}",
                String::from_utf8_lossy(
                    bytes
                        .get(start..(start + 8).min(bytes.len()))
                        .unwrap_or(&[])
                )
            ))
        })?;
        if bytes.get(pos) != Some(&b'&') {
            return Err(bad(format_args!(
                "expected '&' after the {name} at byte {pos} (header is W&H&C&)"
            )));
        }
        pos += 1;
        if value == 0 {
            return Err(bad(format_args!("{name} is 0")));
        }
        *slot = value;
    }
    let [width, height, channels] = dims;
    let body = bytes.get(pos..).unwrap_or(&[]);
    let floats = width
        .checked_mul(height)
        .and_then(|v| v.checked_mul(channels));
    let need = floats.and_then(|v| v.checked_mul(4));
    match need {
        Some(need) if need == body.len() => {}
        Some(need) => {
            return Err(Error::parse(
                file,
                "data",
                format_args!(
                    "header says {width}×{height}×{channels} floats ({need} bytes), but {} bytes \
                     follow the header ({})",
                    body.len(),
                    if body.len() < need {
                        "truncated"
                    } else {
                        "trailing bytes"
                    }
                ),
            ))
        }
        None => {
            return Err(bad(format_args!(
                "{width}×{height}×{channels} overflows the address space"
            )))
        }
    }
    let data = body
        .chunks_exact(4)
        .map(|c| <[u8; 4]>::try_from(c).map_or(f32::NAN, f32::from_le_bytes))
        .collect();
    Ok(DepthMap {
        width,
        height,
        channels,
        data,
    })
}
