//! Retargets a model's 3-D convolutions to the runner's own kernel operator
//! ([`super::conv_op`], docs/DESIGN.md §8) by editing the serialized ONNX model in place.
//!
//! The model folders keep their standard graphs (any runtime runs them, the checksums stay
//! valid); the runner rewrites the bytes it hands onnxruntime. It works on the protobuf wire
//! format itself, field numbers from onnx.proto, so that every field it does not touch is copied
//! byte for byte (a decode into a partial schema would drop them) and the runner needs no
//! protobuf schema: ModelProto.graph = 7, ModelProto.opset_import = 8, GraphProto.node = 1,
//! NodeProto.op_type = 4, NodeProto.attribute = 5, NodeProto.domain = 7, AttributeProto.name =
//! 1, .s = 4, .ints = 8, OperatorSetIdProto.domain = 1, .version = 2.

use super::conv_op::{CONV3D_OP, DOMAIN, DOMAIN_VERSION};

/// What a rewrite did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rewritten {
    /// The model with the eligible convolutions retargeted (the input unchanged when none was).
    pub bytes: Vec<u8>,
    /// How many Conv nodes now run on the runner's kernel.
    pub nodes: usize,
}

/// A malformed model: the wire format did not parse where the rewrite had to look.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("malformed ONNX protobuf: {0}")]
pub struct Malformed(&'static str);

/// One field of a message: its number, wire type, the whole field's bytes (key included) and,
/// for length-delimited fields, the payload; for varints, the value.
struct Field<'a> {
    num: u64,
    wire: u8,
    whole: &'a [u8],
    payload: &'a [u8],
    value: u64,
}

fn varint(buf: &[u8], pos: &mut usize) -> Result<u64, Malformed> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *buf.get(*pos).ok_or(Malformed("truncated varint"))?;
        *pos += 1;
        v |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(Malformed("varint longer than 10 bytes"))
}

fn fields(buf: &[u8]) -> Result<Vec<Field<'_>>, Malformed> {
    let mut out = Vec::new();
    let mut pos = 0;
    while pos < buf.len() {
        let start = pos;
        let key = varint(buf, &mut pos)?;
        let wire = (key & 7) as u8;
        let (mut payload, mut value) = (&buf[0..0], 0);
        match wire {
            0 => value = varint(buf, &mut pos)?,
            1 => pos += 8,
            5 => pos += 4,
            2 => {
                let len = usize::try_from(varint(buf, &mut pos)?)
                    .map_err(|_| Malformed("length overflows"))?;
                let end = pos.checked_add(len).ok_or(Malformed("length overflows"))?;
                payload = buf.get(pos..end).ok_or(Malformed("truncated field"))?;
                pos = end;
            }
            _ => return Err(Malformed("unsupported wire type (groups)")),
        }
        let whole = buf.get(start..pos).ok_or(Malformed("truncated field"))?;
        out.push(Field {
            num: key >> 3,
            wire,
            whole,
            payload,
            value,
        });
    }
    Ok(out)
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8 & 0x7f) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_bytes(out: &mut Vec<u8>, num: u64, payload: &[u8]) {
    put_varint(out, num << 3 | 2);
    put_varint(out, payload.len() as u64);
    out.extend_from_slice(payload);
}

/// The int64 list of an AttributeProto's `ints` (packed or not).
fn ints(attr: &[Field<'_>]) -> Result<Vec<i64>, Malformed> {
    let mut v = Vec::new();
    for f in attr.iter().filter(|f| f.num == 8) {
        match f.wire {
            0 => v.push(f.value as i64),
            2 => {
                let mut pos = 0;
                while pos < f.payload.len() {
                    v.push(varint(f.payload, &mut pos)? as i64);
                }
            }
            _ => return Err(Malformed("ints of the wrong wire type")),
        }
    }
    Ok(v)
}

/// Whether a Conv node's attributes are a case the kernel computes exactly as onnxruntime's
/// Conv does, and faster: a 3-D kernel wider than 1 on every axis, symmetric explicit padding,
/// no dilation. Anything else stays Conv.
fn eligible(node: &[Field<'_>]) -> Result<bool, Malformed> {
    let mut kernel = None;
    for a in node.iter().filter(|f| f.num == 5 && f.wire == 2) {
        let attr = fields(a.payload)?;
        let name = attr
            .iter()
            .find(|f| f.num == 1)
            .map_or(&[][..], |f| f.payload);
        let v = ints(&attr)?;
        match name {
            // a 1x1x1 kernel is a plain GEMM that onnxruntime runs without an im2col buffer,
            // faster than the implicit-GEMM kernel whose k loop it would leave nearly empty
            b"kernel_shape" => kernel = Some(v.len() == 3 && v.iter().all(|&k| k > 1)),
            b"pads" => {
                if v.len() != 6 || v[..3] != v[3..] || v.iter().any(|&p| p < 0) {
                    return Ok(false);
                }
            }
            // strided convolutions (the hourglasses' way down) ran slower on the kernel than on
            // onnxruntime's Conv (docs/DESIGN.md §8)
            b"strides" => {
                if v.len() != 3 || v.iter().any(|&s| s != 1) {
                    return Ok(false);
                }
            }
            b"dilations" => {
                if v.iter().any(|&d| d != 1) {
                    return Ok(false);
                }
            }
            b"group" => {}
            b"auto_pad" => {
                let s = attr
                    .iter()
                    .find(|f| f.num == 4)
                    .map_or(&[][..], |f| f.payload);
                if !s.is_empty() && s != b"NOTSET" {
                    return Ok(false);
                }
            }
            _ => return Ok(false),
        }
    }
    Ok(kernel == Some(true))
}

/// The node retargeted to the kernel operator, or None when it stays as it is.
fn node(buf: &[u8]) -> Result<Option<Vec<u8>>, Malformed> {
    let f = fields(buf)?;
    let op = f.iter().find(|x| x.num == 4).map_or(&[][..], |x| x.payload);
    let domain = f.iter().find(|x| x.num == 7).map_or(&[][..], |x| x.payload);
    if op != b"Conv" || !(domain.is_empty() || domain == b"ai.onnx") || !eligible(&f)? {
        return Ok(None);
    }
    let mut out = Vec::with_capacity(buf.len() + 16);
    for x in f.iter().filter(|x| x.num != 7) {
        if x.num == 4 {
            put_bytes(&mut out, 4, CONV3D_OP.as_bytes());
        } else {
            out.extend_from_slice(x.whole);
        }
    }
    put_bytes(&mut out, 7, DOMAIN.as_bytes());
    Ok(Some(out))
}

fn graph(buf: &[u8]) -> Result<(Vec<u8>, usize), Malformed> {
    let mut out = Vec::with_capacity(buf.len() + 1024);
    let mut n = 0;
    for f in fields(buf)? {
        match (f.num, f.wire) {
            (1, 2) => match node(f.payload)? {
                Some(new) => {
                    put_bytes(&mut out, 1, &new);
                    n += 1;
                }
                None => out.extend_from_slice(f.whole),
            },
            _ => out.extend_from_slice(f.whole),
        }
    }
    Ok((out, n))
}

/// Retargets every eligible 3-D Conv node of the serialized `model` to the runner's kernel
/// operator and declares its domain; a model without one comes back unchanged.
pub fn retarget_conv3d(model: &[u8]) -> Result<Rewritten, Malformed> {
    let mut out = Vec::with_capacity(model.len() + 1024);
    let mut nodes = 0;
    let mut declared = false;
    for f in fields(model)? {
        match (f.num, f.wire) {
            (7, 2) => {
                let (g, n) = graph(f.payload)?;
                nodes += n;
                put_bytes(&mut out, 7, &g);
            }
            (8, 2) => {
                let d = fields(f.payload)?;
                declared |= d
                    .iter()
                    .any(|x| x.num == 1 && x.payload == DOMAIN.as_bytes());
                out.extend_from_slice(f.whole);
            }
            _ => out.extend_from_slice(f.whole),
        }
    }
    if nodes == 0 {
        return Ok(Rewritten {
            bytes: model.to_vec(),
            nodes,
        });
    }
    if !declared {
        let mut opset = Vec::new();
        put_bytes(&mut opset, 1, DOMAIN.as_bytes());
        put_varint(&mut opset, 2 << 3);
        put_varint(&mut opset, DOMAIN_VERSION);
        put_bytes(&mut out, 8, &opset);
    }
    Ok(Rewritten { bytes: out, nodes })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn attr_ints(name: &str, v: &[i64], packed: bool) -> Vec<u8> {
        let mut a = Vec::new();
        put_bytes(&mut a, 1, name.as_bytes());
        if packed {
            let mut p = Vec::new();
            v.iter().for_each(|&x| put_varint(&mut p, x as u64));
            put_bytes(&mut a, 8, &p);
        } else {
            for &x in v {
                put_varint(&mut a, 8 << 3);
                put_varint(&mut a, x as u64);
            }
        }
        a
    }

    fn conv(kernel: &[i64], pads: &[i64], packed: bool) -> Vec<u8> {
        let mut n = Vec::new();
        for s in ["x", "w"] {
            put_bytes(&mut n, 1, s.as_bytes());
        }
        put_bytes(&mut n, 2, b"y");
        put_bytes(&mut n, 4, b"Conv");
        put_bytes(&mut n, 5, &attr_ints("kernel_shape", kernel, packed));
        put_bytes(&mut n, 5, &attr_ints("pads", pads, packed));
        n
    }

    fn model(nodes: &[Vec<u8>]) -> Vec<u8> {
        let mut g = Vec::new();
        for n in nodes {
            put_bytes(&mut g, 1, n);
        }
        put_bytes(&mut g, 2, b"graph-name");
        let mut m = Vec::new();
        put_varint(&mut m, 1 << 3);
        put_varint(&mut m, 8);
        let mut opset = Vec::new();
        put_bytes(&mut opset, 1, b"");
        put_varint(&mut opset, 2 << 3);
        put_varint(&mut opset, 17);
        put_bytes(&mut m, 8, &opset);
        put_bytes(&mut m, 7, &g);
        m
    }

    fn op_and_domain(node: &[u8]) -> (Vec<u8>, Vec<u8>) {
        let f = fields(node).unwrap();
        let get = |k| {
            f.iter()
                .find(|x| x.num == k)
                .map_or(vec![], |x| x.payload.to_vec())
        };
        (get(4), get(7))
    }

    #[test]
    fn only_symmetric_3d_convolutions_are_retargeted_and_the_rest_is_kept() {
        let nodes = vec![
            conv(&[3, 3, 3], &[1, 1, 1, 1, 1, 1], false),
            conv(&[3, 3], &[1, 1, 1, 1], false),
            conv(&[3, 3, 3], &[1, 1, 1, 0, 1, 1], true),
            conv(&[1, 1, 1], &[0, 0, 0, 0, 0, 0], true),
        ];
        let m = model(&nodes);
        let r = retarget_conv3d(&m).unwrap();
        assert_eq!(r.nodes, 1);
        let top = fields(&r.bytes).unwrap();
        let g = top.iter().find(|f| f.num == 7).unwrap();
        let gf = fields(g.payload).unwrap();
        let got: Vec<_> = gf
            .iter()
            .filter(|f| f.num == 1)
            .map(|f| op_and_domain(f.payload))
            .collect();
        let ours = (CONV3D_OP.as_bytes().to_vec(), DOMAIN.as_bytes().to_vec());
        let plain = (b"Conv".to_vec(), vec![]);
        assert_eq!(got, vec![ours, plain.clone(), plain.clone(), plain]);
        // untouched fields travel byte for byte
        assert!(gf.iter().any(|f| f.num == 2 && f.payload == b"graph-name"));
        assert_eq!(top[0].whole, &m[..2]);
        // the domain is declared once, next to the standard opset
        let domains: Vec<_> = top
            .iter()
            .filter(|f| f.num == 8)
            .map(|f| fields(f.payload).unwrap()[0].payload.to_vec())
            .collect();
        assert_eq!(domains, vec![b"".to_vec(), DOMAIN.as_bytes().to_vec()]);
        // and a second pass finds nothing left to do
        let again = retarget_conv3d(&r.bytes).unwrap();
        assert_eq!((again.nodes, again.bytes), (0, r.bytes));
    }

    #[test]
    fn models_without_3d_convolutions_come_back_unchanged_and_garbage_is_refused() {
        let m = model(&[conv(&[3, 3], &[1, 1, 1, 1], false)]);
        assert_eq!(retarget_conv3d(&m).unwrap().bytes, m);
        let mut cut = model(&[conv(&[3, 3, 3], &[1; 6], false)]);
        cut.truncate(cut.len() - 3);
        assert!(retarget_conv3d(&cut).is_err());
        assert!(retarget_conv3d(&[0x0b, 0x01]).is_err());
    }
}
