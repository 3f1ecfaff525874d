//! cbem-export: a small ONNX graph builder over candle-onnx's protobuf types.
//!
//! Model layers describe themselves through [`GraphBuilder`]: the same struct that runs the candle
//! forward emits its ONNX nodes, and its weights become initializers named by their VarBuilder
//! paths, so safetensors and ONNX share one naming.

#![warn(missing_docs)]

use candle_core::{DType, Tensor};
use candle_onnx::onnx::{
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto,
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
};
use prost::Message;

pub use candle_onnx;

/// ONNX opset the project emits (Resize, Pad with tensor pads, GatherElements all present).
pub const OPSET: i64 = 17;
/// ONNX IR version matching [`OPSET`].
pub const IR_VERSION: i64 = 8;

/// Errors of the export crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor could not be read out of candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The graph is inconsistent (duplicate names, unknown outputs).
    #[error("graph: {0}")]
    Graph(String),
}

/// The export crate's result alias.
pub type Result<T> = std::result::Result<T, Error>;

/// One dimension of a graph input or output: fixed, or a symbolic name such as "H".
#[derive(Debug, Clone)]
pub enum Dim {
    /// A fixed size.
    Fixed(i64),
    /// A named dynamic size.
    Param(String),
}

impl From<i64> for Dim {
    fn from(v: i64) -> Self {
        Dim::Fixed(v)
    }
}

impl From<&str> for Dim {
    fn from(v: &str) -> Self {
        Dim::Param(v.to_string())
    }
}

/// A node attribute.
#[derive(Debug, Clone)]
pub enum Attr {
    /// Integer attribute.
    Int(&'static str, i64),
    /// Integer list attribute.
    Ints(&'static str, Vec<i64>),
    /// Float attribute.
    Float(&'static str, f32),
    /// String attribute.
    Str(&'static str, String),
}

impl Attr {
    fn to_proto(&self) -> AttributeProto {
        let mut a = AttributeProto::default();
        match self {
            Attr::Int(n, v) => {
                a.name = n.to_string();
                a.r#type = AttributeType::Int as i32;
                a.i = *v;
            }
            Attr::Ints(n, v) => {
                a.name = n.to_string();
                a.r#type = AttributeType::Ints as i32;
                a.ints = v.clone();
            }
            Attr::Float(n, v) => {
                a.name = n.to_string();
                a.r#type = AttributeType::Float as i32;
                a.f = *v;
            }
            Attr::Str(n, v) => {
                a.name = n.to_string();
                a.r#type = AttributeType::String as i32;
                a.s = v.as_bytes().to_vec();
            }
        }
        a
    }
}

fn value_info(name: &str, elem: DataType, dims: &[Dim]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| tensor_shape_proto::Dimension {
            value: Some(match d {
                Dim::Fixed(v) => tensor_shape_proto::dimension::Value::DimValue(*v),
                Dim::Param(s) => tensor_shape_proto::dimension::Value::DimParam(s.clone()),
            }),
            denotation: String::new(),
        })
        .collect();
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: elem as i32,
                shape: Some(TensorShapeProto { dim }),
            })),
            denotation: String::new(),
        }),
        doc_string: String::new(),
    }
}

/// Builds one ONNX graph node by node. Value names are generated (`t<N>`) unless given.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    name: String,
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    init_names: std::collections::HashSet<String>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    counter: usize,
    scope: Vec<String>,
}

impl GraphBuilder {
    /// A new, empty graph.
    pub fn new(name: &str) -> Self {
        GraphBuilder {
            name: name.to_string(),
            ..Default::default()
        }
    }

    /// Declares a float32 graph input and returns its value name.
    pub fn input(&mut self, name: &str, dims: &[Dim]) -> String {
        self.inputs.push(value_info(name, DataType::Float, dims));
        name.to_string()
    }

    /// Declares a float32 graph input that the caller may omit: `default` is stored as an
    /// initializer under the same name, which ONNX (IR >= 4) treats as the input's default value
    /// and onnxruntime lets a caller override by feeding the input. This is how an input is added
    /// to an existing graph contract without breaking callers that do not know it.
    pub fn input_with_default(
        &mut self,
        name: &str,
        dims: &[Dim],
        default: &Tensor,
    ) -> Result<String> {
        if self.init_names.contains(name) || self.inputs.iter().any(|i| i.name == name) {
            return Err(Error::Graph(format!("{name:?} is already defined")));
        }
        let want: Vec<Option<i64>> = dims
            .iter()
            .map(|d| match d {
                Dim::Fixed(v) => Some(*v),
                Dim::Param(_) => None,
            })
            .collect();
        let got = default.dims();
        // A default whose shape contradicts the declared input would be rejected by runtimes
        // only at load time, far from the cause.
        if got.len() != want.len()
            || got
                .iter()
                .zip(&want)
                .any(|(&g, w)| w.is_some_and(|w| w != g as i64))
        {
            return Err(Error::Graph(format!(
                "default of {name:?} has shape {got:?}, the input is declared {want:?}"
            )));
        }
        self.weight_tensor(name, default)?;
        self.inputs.push(value_info(name, DataType::Float, dims));
        Ok(name.to_string())
    }

    /// Declares a float32 graph output; `value` is renamed to `name` through an Identity node.
    pub fn output(&mut self, value: &str, name: &str, dims: &[Dim]) {
        self.node_to("Identity", &[value], name, vec![]);
        self.outputs.push(value_info(name, DataType::Float, dims));
    }

    /// Pushes a name scope used for node names (readability of the exported graph only).
    pub fn push_scope(&mut self, s: &str) {
        self.scope.push(s.to_string());
    }

    /// Pops the innermost name scope.
    pub fn pop_scope(&mut self) {
        self.scope.pop();
    }

    fn fresh(&mut self) -> String {
        self.counter += 1;
        format!("t{}", self.counter)
    }

    /// Adds a float32 initializer holding `t` under `name` (a VarBuilder path), with `t`'s shape.
    /// Adding the same name twice returns the existing one, so shared weights are stored once.
    pub fn weight_tensor(&mut self, name: &str, t: &Tensor) -> Result<String> {
        if self.init_names.contains(name) {
            return Ok(name.to_string());
        }
        let dims: Vec<i64> = t.dims().iter().map(|&d| d as i64).collect();
        let data: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        self.push_f32(name, &dims, &data);
        Ok(name.to_string())
    }

    fn push_f32(&mut self, name: &str, dims: &[i64], data: &[f32]) {
        let raw = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            dims: dims.to_vec(),
            data_type: DataType::Float as i32,
            raw_data: raw,
            name: name.to_string(),
            ..Default::default()
        });
        self.init_names.insert(name.to_string());
    }

    /// A float32 constant (anonymous initializer).
    pub fn const_f32(&mut self, dims: &[i64], data: &[f32]) -> String {
        let name = format!("c{}", self.fresh());
        self.push_f32(&name, dims, data);
        name
    }

    /// A float32 scalar constant (rank 0).
    pub fn scalar_f32(&mut self, v: f32) -> String {
        self.const_f32(&[], &[v])
    }

    /// An int64 constant vector (shapes, axes, pads, slice bounds).
    pub fn const_i64(&mut self, data: &[i64]) -> String {
        let name = format!("c{}", self.fresh());
        let raw = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            dims: vec![data.len() as i64],
            data_type: DataType::Int64 as i32,
            raw_data: raw,
            name: name.clone(),
            ..Default::default()
        });
        self.init_names.insert(name.clone());
        name
    }

    /// Adds a node with one generated output and returns the output's name.
    pub fn node(&mut self, op: &str, inputs: &[&str], attrs: Vec<Attr>) -> String {
        let out = self.fresh();
        self.node_to(op, inputs, &out, attrs);
        out
    }

    /// Adds a node whose single output has a given name.
    pub fn node_to(&mut self, op: &str, inputs: &[&str], out: &str, attrs: Vec<Attr>) {
        let name = if self.scope.is_empty() {
            format!("{op}_{}", self.counter)
        } else {
            format!("{}/{op}_{}", self.scope.join("/"), self.counter)
        };
        self.counter += 1;
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.to_string()],
            name,
            op_type: op.to_string(),
            attribute: attrs.iter().map(Attr::to_proto).collect(),
            ..Default::default()
        });
    }

    /// Number of nodes so far.
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Finishes the graph into a model with the project's opset, IR version and producer.
    pub fn finish(self, producer_version: &str) -> ModelProto {
        ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
            }],
            producer_name: "cbem-stereo".to_string(),
            producer_version: producer_version.to_string(),
            graph: Some(GraphProto {
                node: self.nodes,
                name: self.name,
                initializer: self.initializers,
                input: self.inputs,
                output: self.outputs,
                ..Default::default()
            }),
            ..Default::default()
        }
    }
}

/// Serialises a model to protobuf bytes.
pub fn encode(model: &ModelProto) -> Vec<u8> {
    model.encode_to_vec()
}

// Small op helpers shared by the model's layers: each returns the output value name.
impl GraphBuilder {
    /// `a + b` (broadcasting).
    pub fn add(&mut self, a: &str, b: &str) -> String {
        self.node("Add", &[a, b], vec![])
    }
    /// `a - b`.
    pub fn sub(&mut self, a: &str, b: &str) -> String {
        self.node("Sub", &[a, b], vec![])
    }
    /// `a * b`.
    pub fn mul(&mut self, a: &str, b: &str) -> String {
        self.node("Mul", &[a, b], vec![])
    }
    /// `a / b`.
    pub fn div(&mut self, a: &str, b: &str) -> String {
        self.node("Div", &[a, b], vec![])
    }
    /// `x * s` for a float scalar.
    pub fn mul_scalar(&mut self, x: &str, s: f32) -> String {
        let c = self.scalar_f32(s);
        self.mul(x, &c)
    }
    /// `x + s` for a float scalar.
    pub fn add_scalar(&mut self, x: &str, s: f32) -> String {
        let c = self.scalar_f32(s);
        self.add(x, &c)
    }
    /// Mean over `axes`, keeping dimensions.
    pub fn reduce_mean(&mut self, x: &str, axes: &[i64]) -> String {
        self.node(
            "ReduceMean",
            &[x],
            vec![Attr::Ints("axes", axes.to_vec()), Attr::Int("keepdims", 1)],
        )
    }
    /// Sum over `axes` (opset 13+: axes as an input), keeping dimensions or not.
    pub fn reduce_sum(&mut self, x: &str, axes: &[i64], keepdims: bool) -> String {
        let a = self.const_i64(axes);
        self.node(
            "ReduceSum",
            &[x, &a],
            vec![Attr::Int("keepdims", keepdims as i64)],
        )
    }
    /// Concatenation along `axis`.
    pub fn concat(&mut self, xs: &[&str], axis: i64) -> String {
        self.node("Concat", xs, vec![Attr::Int("axis", axis)])
    }
    /// Inserts size-1 axes.
    pub fn unsqueeze(&mut self, x: &str, axes: &[i64]) -> String {
        let a = self.const_i64(axes);
        self.node("Unsqueeze", &[x, &a], vec![])
    }
    /// Removes size-1 axes.
    pub fn squeeze(&mut self, x: &str, axes: &[i64]) -> String {
        let a = self.const_i64(axes);
        self.node("Squeeze", &[x, &a], vec![])
    }
    /// Slice along `axes` with static `starts`/`ends` (ends may be i64::MAX or negative).
    pub fn slice(&mut self, x: &str, starts: &[i64], ends: &[i64], axes: &[i64]) -> String {
        let s = self.const_i64(starts);
        let e = self.const_i64(ends);
        let a = self.const_i64(axes);
        self.node("Slice", &[x, &s, &e, &a], vec![])
    }
    /// Leaky ReLU.
    pub fn leaky_relu(&mut self, x: &str, alpha: f32) -> String {
        self.node("LeakyRelu", &[x], vec![Attr::Float("alpha", alpha)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn builds_a_model_that_candle_onnx_evaluates() {
        let mut g = GraphBuilder::new("t");
        let x = g.input("x", &[1.into(), 3.into()]);
        let w = Tensor::new(&[[1f32, 2., 3.]], &Device::Cpu).unwrap();
        let wn = g.weight_tensor("layer.weight", &w).unwrap();
        let y = g.mul(&x, &wn);
        let y = g.add_scalar(&y, 1.0);
        g.output(&y, "y", &[1.into(), 3.into()]);
        let model = g.finish("test");
        let bytes = encode(&model);
        let back = ModelProto::decode(bytes.as_slice()).unwrap();
        let mut inputs = std::collections::HashMap::new();
        inputs.insert(
            "x".to_string(),
            Tensor::new(&[[1f32, 1., 2.]], &Device::Cpu).unwrap(),
        );
        let out = candle_onnx::simple_eval(&back, inputs).unwrap();
        let y: Vec<Vec<f32>> = out["y"].to_vec2().unwrap();
        assert_eq!(y, vec![vec![2.0, 3.0, 7.0]]);
    }

    #[test]
    fn an_input_with_a_default_can_be_omitted() {
        let mut g = GraphBuilder::new("t");
        let x = g.input("x", &[1.into(), 3.into()]);
        let d = Tensor::new(&[[10f32, 20., 30.]], &Device::Cpu).unwrap();
        let b = g
            .input_with_default("b", &[1.into(), 3.into()], &d)
            .unwrap();
        let y = g.add(&x, &b);
        g.output(&y, "y", &[1.into(), 3.into()]);
        let model = g.finish("test");
        let graph = model.graph.as_ref().unwrap();
        assert!(graph.input.iter().any(|i| i.name == "b"));
        assert!(graph.initializer.iter().any(|i| i.name == "b"));
        let mut inputs = std::collections::HashMap::new();
        inputs.insert(
            "x".to_string(),
            Tensor::new(&[[1f32, 1., 2.]], &Device::Cpu).unwrap(),
        );
        // candle-onnx always uses the initializer (it cannot override); onnxruntime's override
        // is covered by the workspace tests.
        let out = candle_onnx::simple_eval(&model, inputs).unwrap();
        let y: Vec<Vec<f32>> = out["y"].to_vec2().unwrap();
        assert_eq!(y, vec![vec![11.0, 21.0, 32.0]]);
    }

    #[test]
    fn a_default_of_the_wrong_shape_is_refused() {
        let mut g = GraphBuilder::new("t");
        let d = Tensor::zeros((1, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(g
            .input_with_default("b", &[1.into(), 3.into()], &d)
            .is_err());
        let d = Tensor::zeros((1, 3), DType::F32, &Device::Cpu).unwrap();
        g.input_with_default("b", &[1.into(), 3.into()], &d)
            .unwrap();
        assert!(g
            .input_with_default("b", &[1.into(), 3.into()], &d)
            .is_err());
    }

    #[test]
    fn shared_weights_are_stored_once() {
        let mut g = GraphBuilder::new("t");
        let w = Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap();
        g.weight_tensor("a.weight", &w).unwrap();
        g.weight_tensor("a.weight", &w).unwrap();
        let m = g.finish("test");
        assert_eq!(m.graph.unwrap().initializer.len(), 1);
    }
}
