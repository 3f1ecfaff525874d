//! Retargets a model's 3-D convolutions and its hourglasses' upsampling transposed
//! convolutions to the runner's own kernel operators ([`super::conv_op`], docs/DESIGN.md §8)
//! by editing the serialized ONNX model in place.
//!
//! The model folders keep their standard graphs (any runtime runs them, the checksums stay
//! valid); the runner rewrites the bytes it hands onnxruntime. It works on the protobuf wire
//! format itself, field numbers from onnx.proto, so that every field it does not touch is copied
//! byte for byte (a decode into a partial schema would drop them) and the runner needs no
//! protobuf schema: ModelProto.graph = 7, ModelProto.opset_import = 8, GraphProto.node = 1,
//! NodeProto.op_type = 4, NodeProto.attribute = 5, NodeProto.domain = 7, AttributeProto.name =
//! 1, .s = 4, .ints = 8, OperatorSetIdProto.domain = 1, .version = 2.

use super::conv_op::{CONV3D_OP, DOMAIN, DOMAIN_VERSION, LEAKY_ATTR, UP3D_OP};
use std::collections::HashMap;

/// What a rewrite did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rewritten {
    /// The model with the eligible convolutions retargeted (the input unchanged when none was).
    pub bytes: Vec<u8>,
    /// How many Conv nodes now run on the runner's kernel.
    pub nodes: usize,
    /// How many ConvTranspose nodes now run on the runner's upsampling kernel.
    pub ups: usize,
    /// How many of them absorbed the activation that followed them.
    pub fused: usize,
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

/// An AttributeProto's own fields, its name and its int64 list.
type Attribute<'a> = (Vec<Field<'a>>, &'a [u8], Vec<i64>);

/// The parts of the AttributeProto in field `a`.
fn attribute<'a>(a: &Field<'a>) -> Result<Attribute<'a>, Malformed> {
    let attr = fields(a.payload)?;
    let name = attr
        .iter()
        .find(|f| f.num == 1)
        .map_or(&[][..], |f| f.payload);
    let v = ints(&attr)?;
    Ok((attr, name, v))
}

/// Whether a Conv node's attributes are a case the kernel computes exactly as onnxruntime's
/// Conv does, and faster: a 3-D kernel wider than 1 on every axis, symmetric explicit padding,
/// no dilation. Anything else stays Conv.
fn eligible(node: &[Field<'_>]) -> Result<bool, Malformed> {
    let mut kernel = None;
    for a in node.iter().filter(|f| f.num == 5 && f.wire == 2) {
        let (attr, name, v) = attribute(a)?;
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

/// Whether a ConvTranspose node is the one shape the upsampling kernel computes: 3x3x3, stride
/// 2, padding 1 and output padding 1 on every axis, one group, no dilation, no output shape.
fn eligible_up(node: &[Field<'_>]) -> Result<bool, Malformed> {
    let mut seen = 0;
    for a in node.iter().filter(|f| f.num == 5 && f.wire == 2) {
        let (attr, name, v) = attribute(a)?;
        let want: &[i64] = match name {
            b"kernel_shape" => &[3, 3, 3],
            b"strides" => &[2, 2, 2],
            b"pads" => &[1; 6],
            b"output_padding" => &[1, 1, 1],
            b"dilations" => &[1, 1, 1],
            b"group" => {
                if attr.iter().any(|f| f.num == 3 && f.value != 1) {
                    return Ok(false);
                }
                continue;
            }
            _ => return Ok(false),
        };
        if v != want {
            return Ok(false);
        }
        seen += usize::from(name != b"dilations");
    }
    Ok(seen == 4)
}

/// One node of the graph: its field, op type, domain, inputs and outputs.
struct Node<'a> {
    fields: Vec<Field<'a>>,
    op: &'a [u8],
    domain: &'a [u8],
    inputs: Vec<&'a [u8]>,
    outputs: Vec<&'a [u8]>,
}

impl<'a> Node<'a> {
    fn parse(buf: &'a [u8]) -> Result<Self, Malformed> {
        let fields = fields(buf)?;
        let get = |k| {
            fields
                .iter()
                .find(|x| x.num == k)
                .map_or(&[][..], |x| x.payload)
        };
        let all = |k| {
            fields
                .iter()
                .filter(|x| x.num == k)
                .map(|x| x.payload)
                .collect()
        };
        Ok(Node {
            op: get(4),
            domain: get(7),
            inputs: all(1),
            outputs: all(2),
            fields,
        })
    }

    fn standard(&self) -> bool {
        self.domain.is_empty() || self.domain == b"ai.onnx"
    }

    /// The slope of this node as an activation the kernel can fuse: LeakyRelu (its alpha,
    /// ONNX's default 0.01) or Relu (0).
    fn activation(&self) -> Result<Option<f32>, Malformed> {
        if !self.standard() || self.inputs.len() != 1 || self.outputs.len() != 1 {
            return Ok(None);
        }
        match self.op {
            b"Relu" => Ok(Some(0.0)),
            b"LeakyRelu" => {
                let mut alpha = 0.01;
                for a in self.fields.iter().filter(|f| f.num == 5 && f.wire == 2) {
                    let attr = fields(a.payload)?;
                    let name = attr
                        .iter()
                        .find(|f| f.num == 1)
                        .map_or(&[][..], |f| f.payload);
                    if name == b"alpha" {
                        let f = attr.iter().find(|f| f.num == 2 && f.wire == 5);
                        let raw = f.ok_or(Malformed("alpha without a float"))?.whole;
                        let bytes: [u8; 4] = raw[raw.len() - 4..].try_into().unwrap_or([0; 4]);
                        alpha = f32::from_le_bytes(bytes);
                    }
                }
                Ok(Some(alpha).filter(|a| (0.0..=1.0).contains(a)))
            }
            _ => Ok(None),
        }
    }
}

/// The node `conv` retargeted to the kernel operator `op`, writing `out` instead of its own
/// output, with a fused activation of slope `leaky` when given.
fn retargeted(conv: &Node<'_>, op: &str, out: Option<&[u8]>, leaky: Option<f32>) -> Vec<u8> {
    let mut b = Vec::new();
    for x in conv.fields.iter().filter(|x| x.num != 7) {
        match (x.num, out) {
            (4, _) => put_bytes(&mut b, 4, op.as_bytes()),
            (2, Some(o)) => put_bytes(&mut b, 2, o),
            _ => b.extend_from_slice(x.whole),
        }
    }
    if let Some(alpha) = leaky {
        let mut a = Vec::new();
        put_bytes(&mut a, 1, LEAKY_ATTR.as_bytes());
        put_varint(&mut a, 2 << 3 | 5);
        a.extend_from_slice(&alpha.to_le_bytes());
        put_varint(&mut a, 20 << 3);
        put_varint(&mut a, 1); // AttributeProto.AttributeType.FLOAT
        put_bytes(&mut b, 5, &a);
    }
    put_bytes(&mut b, 7, DOMAIN.as_bytes());
    b
}

/// The graph with its eligible Conv nodes retargeted; a Conv whose output only feeds one
/// LeakyRelu or Relu (and is no graph output) absorbs it, as onnxruntime's own Conv fusion
/// would; eligible ConvTranspose nodes go to the upsampling operator. Returns the graph, how
/// many Conv nodes were retargeted and fused, and how many ConvTranspose nodes retargeted.
fn graph(buf: &[u8]) -> Result<(Vec<u8>, [usize; 3]), Malformed> {
    let top = fields(buf)?;
    let mut nodes = Vec::new();
    for (i, f) in top.iter().enumerate() {
        if (f.num, f.wire) == (1, 2) {
            nodes.push((i, Node::parse(f.payload)?));
        }
    }
    // how many times each value is read, and by which node (the last one)
    let mut uses: HashMap<&[u8], (usize, usize)> = HashMap::new();
    for (k, (_, n)) in nodes.iter().enumerate() {
        for &v in &n.inputs {
            let e = uses.entry(v).or_insert((0, k));
            *e = (e.0 + 1, k);
        }
    }
    for f in top.iter().filter(|f| (f.num, f.wire) == (12, 2)) {
        let name = fields(f.payload)?
            .iter()
            .find(|x| x.num == 1)
            .map_or(&[][..], |x| x.payload);
        uses.entry(name).or_insert((0, usize::MAX)).0 += 1;
    }
    let mut replace: HashMap<usize, Vec<u8>> = HashMap::new();
    let mut dropped = std::collections::HashSet::new();
    let mut ups = 0;
    for (k, (i, n)) in nodes.iter().enumerate() {
        if n.op == b"ConvTranspose" && n.standard() && eligible_up(&n.fields)? {
            replace.insert(*i, retargeted(n, UP3D_OP, None, None));
            ups += 1;
            continue;
        }
        if n.op != b"Conv" || !n.standard() || !eligible(&n.fields)? {
            continue;
        }
        let fuse = match (
            n.outputs.as_slice(),
            uses.get(n.outputs.first().copied().unwrap_or(b"")),
        ) {
            ([_], Some(&(1, j))) if j != usize::MAX && j > k => {
                let act = &nodes[j].1;
                act.activation()?.map(|a| (j, act.outputs[0], a))
            }
            _ => None,
        };
        let bytes = match fuse {
            Some((j, out, alpha)) => {
                dropped.insert(nodes[j].0);
                retargeted(n, CONV3D_OP, Some(out), Some(alpha))
            }
            None => retargeted(n, CONV3D_OP, None, None),
        };
        replace.insert(*i, bytes);
    }
    let mut out = Vec::with_capacity(buf.len() + 1024);
    for (i, f) in top.iter().enumerate() {
        if dropped.contains(&i) {
            continue;
        }
        match replace.get(&i) {
            Some(new) => put_bytes(&mut out, 1, new),
            None => out.extend_from_slice(f.whole),
        }
    }
    Ok((out, [replace.len() - ups, dropped.len(), ups]))
}

/// Retargets every eligible 3-D Conv and ConvTranspose node of the serialized `model` to the
/// runner's kernel operators and declares their domain; a model without one comes back
/// unchanged.
pub fn retarget_conv3d(model: &[u8]) -> Result<Rewritten, Malformed> {
    let mut out = Vec::with_capacity(model.len() + 1024);
    let (mut nodes, mut fused, mut ups) = (0, 0, 0);
    let mut declared = false;
    for f in fields(model)? {
        match (f.num, f.wire) {
            (7, 2) => {
                let (g, [n, k, u]) = graph(f.payload)?;
                (nodes, fused, ups) = (nodes + n, fused + k, ups + u);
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
    if nodes + ups == 0 {
        return Ok(Rewritten {
            bytes: model.to_vec(),
            nodes,
            ups,
            fused,
        });
    }
    if !declared {
        let mut opset = Vec::new();
        put_bytes(&mut opset, 1, DOMAIN.as_bytes());
        put_varint(&mut opset, 2 << 3);
        put_varint(&mut opset, DOMAIN_VERSION);
        put_bytes(&mut out, 8, &opset);
    }
    Ok(Rewritten {
        bytes: out,
        nodes,
        ups,
        fused,
    })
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
        conv_to("y", kernel, pads, packed)
    }

    fn conv_to(out: &str, kernel: &[i64], pads: &[i64], packed: bool) -> Vec<u8> {
        let mut n = Vec::new();
        for s in ["x", "w"] {
            put_bytes(&mut n, 1, s.as_bytes());
        }
        put_bytes(&mut n, 2, out.as_bytes());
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

    fn conv_transpose(strides: &[i64]) -> Vec<u8> {
        let mut n = Vec::new();
        for s in ["x", "w", "b"] {
            put_bytes(&mut n, 1, s.as_bytes());
        }
        put_bytes(&mut n, 2, b"u");
        put_bytes(&mut n, 4, b"ConvTranspose");
        put_bytes(&mut n, 5, &attr_ints("kernel_shape", &[3, 3, 3], false));
        put_bytes(&mut n, 5, &attr_ints("pads", &[1; 6], false));
        put_bytes(&mut n, 5, &attr_ints("strides", strides, true));
        put_bytes(&mut n, 5, &attr_ints("output_padding", &[1, 1, 1], false));
        n
    }

    #[test]
    fn only_the_doubling_transposed_convolution_goes_to_the_upsampling_kernel() {
        let nodes = vec![conv_transpose(&[2, 2, 2]), conv_transpose(&[1, 1, 1])];
        let r = retarget_conv3d(&model(&nodes)).unwrap();
        assert_eq!((r.nodes, r.ups), (0, 1));
        let top = fields(&r.bytes).unwrap();
        let g = fields(top.iter().find(|f| f.num == 7).unwrap().payload).unwrap();
        let got: Vec<_> = g
            .iter()
            .filter(|f| f.num == 1)
            .map(|f| op_and_domain(f.payload))
            .collect();
        let ours = (UP3D_OP.as_bytes().to_vec(), DOMAIN.as_bytes().to_vec());
        assert_eq!(got, vec![ours, (b"ConvTranspose".to_vec(), vec![])]);
        assert!(top
            .iter()
            .any(|f| f.num == 8 && f.payload.windows(7).any(|w| w == b"ai.cbem")));
    }

    fn leaky(input: &str, out: &str, alpha: f32) -> Vec<u8> {
        let mut n = Vec::new();
        put_bytes(&mut n, 1, input.as_bytes());
        put_bytes(&mut n, 2, out.as_bytes());
        put_bytes(&mut n, 4, b"LeakyRelu");
        let mut a = Vec::new();
        put_bytes(&mut a, 1, b"alpha");
        put_varint(&mut a, 2 << 3 | 5);
        a.extend_from_slice(&alpha.to_le_bytes());
        put_bytes(&mut n, 5, &a);
        n
    }

    #[test]
    fn a_conv_feeding_one_activation_absorbs_it_and_others_do_not() {
        let k = [3, 3, 3];
        let nodes = vec![
            conv_to("a", &k, &[1; 6], false),
            leaky("a", "a2", 0.1),
            // read twice: stays unfused
            conv_to("b", &k, &[1; 6], false),
            leaky("b", "b2", 0.1),
            leaky("b", "b3", 0.2),
        ];
        let r = retarget_conv3d(&model(&nodes)).unwrap();
        assert_eq!((r.nodes, r.fused), (2, 1));
        let top = fields(&r.bytes).unwrap();
        let g = fields(top.iter().find(|f| f.num == 7).unwrap().payload).unwrap();
        let ns: Vec<_> = g
            .iter()
            .filter(|f| f.num == 1)
            .map(|f| Node::parse(f.payload).unwrap())
            .collect();
        let ops: Vec<&[u8]> = ns.iter().map(|n| n.op).collect();
        let conv3d = CONV3D_OP.as_bytes();
        assert_eq!(ops, [conv3d, conv3d, b"LeakyRelu", b"LeakyRelu"]);
        // the fused node writes the activation's output and carries its slope
        assert_eq!(ns[0].outputs, [b"a2"]);
        let attrs: Vec<_> = ns[0]
            .fields
            .iter()
            .filter(|f| f.num == 5)
            .map(|f| fields(f.payload).unwrap())
            .collect();
        let slope = attrs
            .iter()
            .find(|a| a[0].payload == LEAKY_ATTR.as_bytes())
            .expect("fused slope");
        let raw = slope.iter().find(|f| f.num == 2).unwrap().whole;
        assert_eq!(f32::from_le_bytes(raw[1..5].try_into().unwrap()), 0.1);
        assert_eq!(ns[1].outputs, [b"b"]);
    }
}
