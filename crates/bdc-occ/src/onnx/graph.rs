//! A small ONNX graph builder over the protobuf messages of `onnx.proto` (`super::proto`,
//! prost types with the official field numbers): named values with their static
//! shapes, constants as initializers, and one method per standard operator the export uses.
//! Every shape is static (batch 1, the config's image size), so each method also computes its
//! output's shape, which the walk needs (channel splits, resize sizes) and the model declares.
use super::proto as pb;

/// A value of the graph and its shape.
#[derive(Debug, Clone)]
pub struct V {
    pub name: String,
    pub shape: Vec<usize>,
}

impl V {
    pub fn dim(&self, i: usize) -> usize {
        self.shape[i]
    }
}

/// One binary convolution of the exported graph, for the model's metadata: a runtime or a
/// later pass can pack these. Its weight holds sign(W) (±1, 0 where W is exactly 0) and a
/// `Mul` by the per-output-channel α follows it. Where `input_sign` is true its input is a
/// `Sign` output, so the convolution is an XNOR/popcount over {−1, 0, +1}; elsewhere (the BDC
/// unit's 1×1 after its 3×3, the per-channel weight branch) it is a binary-weight
/// convolution of a float input (additions and subtractions).
#[derive(Debug, Clone, serde::Serialize)]
pub struct BinaryConvInfo {
    /// The checkpoint key path of the convolution (`img_bev_encoder_backbone.layers.0.0...`).
    pub module: String,
    /// The ONNX `Conv` node, its ±1 weight initializer and its α initializer (`[C, 1, 1]`).
    pub node: String,
    pub weight: String,
    pub alpha: String,
    pub input_sign: bool,
    /// `[out, in/groups, k, k]`.
    pub shape: Vec<usize>,
    pub stride: usize,
    pub padding: usize,
    pub groups: usize,
}

#[derive(Default)]
pub struct Graph {
    pub nodes: Vec<pb::NodeProto>,
    pub initializers: Vec<pb::TensorProto>,
    pub binary_convs: Vec<BinaryConvInfo>,
    used: std::collections::HashSet<String>,
    signs: std::collections::HashSet<String>,
    /// Constants by hint, with a hash of their shape and bits: a module emitted twice (the 4D
    /// network's image encoder and depth net run once per frame) stores its weights once.
    constants: std::collections::HashMap<String, (V, u64)>,
}

pub enum Attr {
    Int(i64),
    Ints(Vec<i64>),
    Float(f32),
    Str(&'static str),
    Tensor(pb::TensorProto),
}

fn attribute(name: &str, a: Attr) -> pb::AttributeProto {
    use pb::attribute_proto::AttributeType as T;
    let mut p = pb::AttributeProto { name: name.to_string(), ..Default::default() };
    match a {
        Attr::Int(i) => (p.i, p.r#type) = (i, T::Int as i32),
        Attr::Ints(v) => (p.ints, p.r#type) = (v, T::Ints as i32),
        Attr::Float(f) => (p.f, p.r#type) = (f, T::Float as i32),
        Attr::Str(s) => (p.s, p.r#type) = (s.as_bytes().to_vec(), T::String as i32),
        Attr::Tensor(t) => (p.t, p.r#type) = (Some(t), T::Tensor as i32),
    }
    p
}

pub fn f32_tensor(name: &str, shape: &[usize], values: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_string(),
        dims: shape.iter().map(|&d| d as i64).collect(),
        data_type: pb::tensor_proto::DataType::Float as i32,
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

fn i64_tensor(name: &str, shape: &[usize], values: &[i64]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_string(),
        dims: shape.iter().map(|&d| d as i64).collect(),
        data_type: pb::tensor_proto::DataType::Int64 as i32,
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

pub fn value_info(name: &str, shape: &[usize]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value as Dim, Dimension};
    let shape = pb::TensorShapeProto { dim: shape.iter().map(|&d| Dimension { value: Some(Dim::DimValue(d as i64)) }).collect() };
    let tensor = pb::type_proto::Tensor { elem_type: pb::tensor_proto::DataType::Float as i32, shape: Some(shape) };
    pb::ValueInfoProto { name: name.to_string(), r#type: Some(pb::TypeProto { value: Some(pb::type_proto::Value::TensorType(tensor)) }) }
}

/// `[b, c, h, w]` of a `k`×`k` window with `stride`, `pad` on each side and `dilation`.
fn window_out(x: &[usize], co: usize, k: usize, stride: usize, pad: usize, dilation: usize) -> Vec<usize> {
    let span = dilation * (k - 1) + 1;
    vec![x[0], co, (x[2] + 2 * pad - span) / stride + 1, (x[3] + 2 * pad - span) / stride + 1]
}

/// How `Resize` maps output to input coordinates; each matches one of our (and PyTorch's)
/// `interpolate` calls.
#[derive(Debug, Clone, Copy)]
pub enum Resample {
    /// `mode='nearest'`: `floor(out · in / out_size)` (ONNX `asymmetric` + `floor`).
    Nearest,
    /// `bilinear, align_corners=True`.
    LinearAlignCorners,
    /// `bilinear, align_corners=False` (`pytorch_half_pixel`: negative source coordinates
    /// clamp to 0, as PyTorch's do).
    LinearHalfPixel,
}

impl Graph {
    /// A unique value name from a hint (a key path, or an op name).
    pub fn fresh(&mut self, hint: &str) -> String {
        let hint = if hint.is_empty() { "v" } else { hint };
        let mut name = hint.to_string();
        let mut i = 1;
        while !self.used.insert(name.clone()) {
            name = format!("{hint}_{i}");
            i += 1;
        }
        name
    }

    pub fn constant(&mut self, hint: &str, shape: &[usize], values: &[f32]) -> V {
        use std::hash::{Hash, Hasher};
        debug_assert_eq!(shape.iter().product::<usize>(), values.len(), "{hint}");
        let mut h = std::collections::hash_map::DefaultHasher::new();
        shape.hash(&mut h);
        values.iter().for_each(|v| v.to_bits().hash(&mut h));
        let digest = h.finish();
        if let Some((v, d)) = self.constants.get(hint) {
            if *d == digest {
                return v.clone();
            }
        }
        let name = self.fresh(hint);
        self.initializers.push(f32_tensor(&name, shape, values));
        let v = V { name, shape: shape.to_vec() };
        self.constants.insert(hint.to_string(), (v.clone(), digest));
        v
    }

    pub fn ints(&mut self, hint: &str, values: &[i64]) -> V {
        self.ints_shaped(hint, &[values.len()], values)
    }

    pub fn ints_shaped(&mut self, hint: &str, shape: &[usize], values: &[i64]) -> V {
        let name = self.fresh(hint);
        self.initializers.push(i64_tensor(&name, shape, values));
        V { name, shape: shape.to_vec() }
    }

    /// One node with one output of `shape`; `""` inputs are ONNX's omitted optional inputs.
    pub fn node(&mut self, op: &str, hint: &str, inputs: &[&str], attrs: Vec<(&str, Attr)>, shape: Vec<usize>) -> V {
        let name = self.fresh(hint);
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![name.clone()],
            name: name.clone(),
            op_type: op.to_string(),
            attribute: attrs.into_iter().map(|(n, a)| attribute(n, a)).collect(),
            ..Default::default()
        });
        V { name, shape }
    }

    fn unary(&mut self, op: &str, x: &V) -> V {
        let hint = format!("{}/{}", x.name, op.to_lowercase());
        self.node(op, &hint, &[&x.name], vec![], x.shape.clone())
    }

    pub fn relu(&mut self, x: &V) -> V {
        self.unary("Relu", x)
    }

    pub fn abs(&mut self, x: &V) -> V {
        self.unary("Abs", x)
    }

    pub fn sigmoid(&mut self, x: &V) -> V {
        self.unary("Sigmoid", x)
    }

    pub fn sign(&mut self, x: &V) -> V {
        let y = self.unary("Sign", x);
        self.signs.insert(y.name.clone());
        y
    }

    /// Whether `name` is the output of a `Sign` node.
    pub fn is_sign(&self, name: &str) -> bool {
        self.signs.contains(name)
    }

    /// PyTorch's `Softplus` (β = 1, threshold 20): `x` above 20, `ln(1 + eˣ)` below. ONNX's
    /// `Softplus` alone is `ln(1 + eˣ)` everywhere, which some runtimes overflow to ∞ for a
    /// large `x`; the `Where` keeps PyTorch's linear branch (an ∞ in the branch it drops is
    /// harmless).
    pub fn softplus(&mut self, x: &V) -> V {
        let soft = self.unary("Softplus", x);
        let threshold = self.constant(&format!("{}/threshold", x.name), &[], &[20.0]);
        let above = self.node("Greater", &format!("{}/above", x.name), &[&x.name, &threshold.name], vec![], x.shape.clone());
        self.node("Where", &format!("{}/softplus_pt", x.name), &[&above.name, &x.name, &soft.name], vec![], x.shape.clone())
    }

    /// Element-wise `op` with NumPy broadcasting (the output has `a`'s shape: every use here
    /// broadcasts a per-channel constant onto a full tensor, or adds equal shapes).
    pub fn binary(&mut self, op: &str, a: &V, b: &V) -> V {
        let hint = format!("{}/{}", a.name, op.to_lowercase());
        self.node(op, &hint, &[&a.name, &b.name], vec![], a.shape.clone())
    }

    pub fn add(&mut self, a: &V, b: &V) -> V {
        self.binary("Add", a, b)
    }

    pub fn mul(&mut self, a: &V, b: &V) -> V {
        self.binary("Mul", a, b)
    }

    pub fn scale(&mut self, x: &V, s: f32) -> V {
        let c = self.constant(&format!("{}/scale", x.name), &[], &[s]);
        self.mul(x, &c)
    }

    pub fn conv(&mut self, hint: &str, x: &V, w: &V, b: Option<&V>, stride: usize, pad: usize, dilation: usize, groups: usize) -> V {
        let (co, k) = (w.dim(0), w.dim(2));
        let shape = window_out(&x.shape, co, k, stride, pad, dilation);
        let mut inputs = vec![x.name.as_str(), w.name.as_str()];
        if let Some(b) = b {
            inputs.push(&b.name);
        }
        let attrs = vec![
            ("kernel_shape", Attr::Ints(vec![k as i64; 2])),
            ("strides", Attr::Ints(vec![stride as i64; 2])),
            ("pads", Attr::Ints(vec![pad as i64; 4])),
            ("dilations", Attr::Ints(vec![dilation as i64; 2])),
            ("group", Attr::Int(groups as i64)),
        ];
        self.node("Conv", hint, &inputs, attrs, shape)
    }

    /// A 3-D convolution (`nn.Conv3d`, cubic kernel, equal strides and pads): `x` and the
    /// output are `(N, C, D, H, W)`.
    pub fn conv3d(&mut self, hint: &str, x: &V, w: &V, b: Option<&V>, stride: usize, pad: usize) -> V {
        let (co, k) = (w.dim(0), w.dim(2));
        let o = |n: usize| (n + 2 * pad - k) / stride + 1;
        let shape = vec![x.dim(0), co, o(x.dim(2)), o(x.dim(3)), o(x.dim(4))];
        let mut inputs = vec![x.name.as_str(), w.name.as_str()];
        if let Some(b) = b {
            inputs.push(&b.name);
        }
        let attrs = vec![
            ("kernel_shape", Attr::Ints(vec![k as i64; 3])),
            ("strides", Attr::Ints(vec![stride as i64; 3])),
            ("pads", Attr::Ints(vec![pad as i64; 6])),
            ("dilations", Attr::Ints(vec![1; 3])),
            ("group", Attr::Int(1)),
        ];
        self.node("Conv", hint, &inputs, attrs, shape)
    }

    /// `nn.Upsample(scale_factor = s, mode = 'trilinear', align_corners = True)` of a
    /// `(N, C, D, H, W)` tensor.
    pub fn resize3d_align_corners(&mut self, x: &V, s: usize) -> V {
        let shape = vec![x.dim(0), x.dim(1), s * x.dim(2), s * x.dim(3), s * x.dim(4)];
        let sizes = self.ints(&format!("{}/sizes", x.name), &shape.iter().map(|&d| d as i64).collect::<Vec<_>>());
        let attrs = vec![("mode", Attr::Str("linear")), ("coordinate_transformation_mode", Attr::Str("align_corners"))];
        self.node("Resize", &format!("{}/resize3d", x.name), &[&x.name, "", "", &sizes.name], attrs, shape)
    }

    /// Inference batch norm with the running statistics (`BN_EPS`).
    pub fn batch_norm(&mut self, hint: &str, x: &V, gamma: &V, beta: &V, mean: &V, var: &V, eps: f64) -> V {
        let inputs = [x.name.as_str(), &gamma.name, &beta.name, &mean.name, &var.name];
        self.node("BatchNormalization", hint, &inputs, vec![("epsilon", Attr::Float(eps as f32))], x.shape.clone())
    }

    /// 2×2 average pool, stride 2, no padding (`F.avg_pool2d(x, 2)`: odd borders dropped).
    pub fn avg_pool2(&mut self, x: &V) -> V {
        let shape = vec![x.dim(0), x.dim(1), x.dim(2) / 2, x.dim(3) / 2];
        let attrs = vec![("kernel_shape", Attr::Ints(vec![2, 2])), ("strides", Attr::Ints(vec![2, 2]))];
        self.node("AveragePool", &format!("{}/avgpool", x.name), &[&x.name], attrs, shape)
    }

    /// The ResNet stem's 3×3 max pool, stride 2, padding 1 (padding never wins a max).
    pub fn max_pool3(&mut self, x: &V) -> V {
        let shape = window_out(&x.shape, x.dim(1), 3, 2, 1, 1);
        let attrs = vec![("kernel_shape", Attr::Ints(vec![3, 3])), ("strides", Attr::Ints(vec![2, 2])), ("pads", Attr::Ints(vec![1; 4]))];
        self.node("MaxPool", &format!("{}/maxpool", x.name), &[&x.name], attrs, shape)
    }

    pub fn global_avg_pool(&mut self, x: &V) -> V {
        let shape = vec![x.dim(0), x.dim(1), 1, 1];
        self.node("GlobalAveragePool", &format!("{}/gap", x.name), &[&x.name], vec![], shape)
    }

    /// Zero padding at the bottom and right of a 4-D tensor.
    pub fn pad_end(&mut self, x: &V, h: usize, w: usize) -> V {
        let pads = self.ints(&format!("{}/pads", x.name), &[0, 0, 0, 0, 0, 0, h as i64, w as i64]);
        let shape = vec![x.dim(0), x.dim(1), x.dim(2) + h, x.dim(3) + w];
        self.node("Pad", &format!("{}/pad", x.name), &[&x.name, &pads.name], vec![("mode", Attr::Str("constant"))], shape)
    }

    pub fn resize(&mut self, x: &V, h: usize, w: usize, how: Resample) -> V {
        let sizes = self.ints(&format!("{}/sizes", x.name), &[x.dim(0) as i64, x.dim(1) as i64, h as i64, w as i64]);
        let shape = vec![x.dim(0), x.dim(1), h, w];
        let attrs = match how {
            Resample::Nearest => vec![
                ("mode", Attr::Str("nearest")),
                ("coordinate_transformation_mode", Attr::Str("asymmetric")),
                ("nearest_mode", Attr::Str("floor")),
            ],
            Resample::LinearAlignCorners => {
                vec![("mode", Attr::Str("linear")), ("coordinate_transformation_mode", Attr::Str("align_corners"))]
            }
            Resample::LinearHalfPixel => {
                vec![("mode", Attr::Str("linear")), ("coordinate_transformation_mode", Attr::Str("pytorch_half_pixel"))]
            }
        };
        self.node("Resize", &format!("{}/resize", x.name), &[&x.name, "", "", &sizes.name], attrs, shape)
    }

    pub fn concat(&mut self, xs: &[V], axis: usize) -> V {
        let mut shape = xs[0].shape.clone();
        shape[axis] = xs.iter().map(|v| v.dim(axis)).sum();
        let inputs: Vec<&str> = xs.iter().map(|v| v.name.as_str()).collect();
        self.node("Concat", &format!("{}/concat", xs[0].name), &inputs, vec![("axis", Attr::Int(axis as i64))], shape)
    }

    /// `x[:, from..to]` (axis 1).
    pub fn channels(&mut self, x: &V, from: usize, to: usize) -> V {
        self.slice(x, 1, from, to)
    }

    /// `x[from..to]` along `axis`.
    pub fn slice(&mut self, x: &V, axis: usize, from: usize, to: usize) -> V {
        let p = if axis == 1 { format!("{}/ch{from}_{to}", x.name) } else { format!("{}/ax{axis}_{from}_{to}", x.name) };
        let starts = self.ints(&format!("{p}/starts"), &[from as i64]);
        let ends = self.ints(&format!("{p}/ends"), &[to as i64]);
        let axes = self.ints(&format!("{p}/axes"), &[axis as i64]);
        let mut shape = x.shape.clone();
        shape[axis] = to - from;
        self.node("Slice", &p, &[&x.name, &starts.name, &ends.name, &axes.name], vec![], shape)
    }

    /// The sum over `axis`, which is dropped (`ReduceSum`, axes as an input since opset 13).
    pub fn reduce_sum(&mut self, x: &V, axis: usize) -> V {
        let axes = self.ints(&format!("{}/sum_axes", x.name), &[axis as i64]);
        let mut shape = x.shape.clone();
        shape.remove(axis);
        self.node("ReduceSum", &format!("{}/sum", x.name), &[&x.name, &axes.name], vec![("keepdims", Attr::Int(0))], shape)
    }

    /// 1.0 where `x` is exactly 0, else 0.0 (`Equal`, then `Cast` to float).
    pub fn is_zero(&mut self, x: &V) -> V {
        let zero = self.constant(&format!("{}/zero", x.name), &[], &[0.0]);
        let eq = self.node("Equal", &format!("{}/is_zero", x.name), &[&x.name, &zero.name], vec![], x.shape.clone());
        self.node(
            "Cast",
            &format!("{}/as_float", x.name),
            &[&eq.name],
            vec![("to", Attr::Int(pb::tensor_proto::DataType::Float as i64))],
            x.shape.clone(),
        )
    }

    pub fn reshape(&mut self, x: &V, shape: &[usize]) -> V {
        self.reshape_named(&format!("{}/reshape", x.name), x, shape)
    }

    /// [`Graph::reshape`] with the output named from `hint` (the graph's `logits`).
    pub fn reshape_named(&mut self, hint: &str, x: &V, shape: &[usize]) -> V {
        debug_assert_eq!(x.shape.iter().product::<usize>(), shape.iter().product::<usize>(), "{}", x.name);
        let s = self.ints(&format!("{}/shape", x.name), &shape.iter().map(|&d| d as i64).collect::<Vec<_>>());
        self.node("Reshape", hint, &[&x.name, &s.name], vec![], shape.to_vec())
    }

    pub fn transpose(&mut self, x: &V, perm: &[usize]) -> V {
        let shape = perm.iter().map(|&p| x.dim(p)).collect();
        let attrs = vec![("perm", Attr::Ints(perm.iter().map(|&p| p as i64).collect()))];
        self.node("Transpose", &format!("{}/transpose", x.name), &[&x.name], attrs, shape)
    }

    pub fn softmax(&mut self, x: &V, axis: usize) -> V {
        self.node("Softmax", &format!("{}/softmax", x.name), &[&x.name], vec![("axis", Attr::Int(axis as i64))], x.shape.clone())
    }

    /// `x · wᵀ + b` with PyTorch's `[out, in]` weight.
    pub fn linear(&mut self, hint: &str, x: &V, w: &V, b: &V) -> V {
        let shape = vec![x.dim(0), w.dim(0)];
        self.node("Gemm", hint, &[&x.name, &w.name, &b.name], vec![("transB", Attr::Int(1))], shape)
    }

    /// Rows `index` of `x` along axis 0.
    pub fn gather_rows(&mut self, x: &V, index: &V) -> V {
        let mut shape = vec![index.dim(0)];
        shape.extend_from_slice(&x.shape[1..]);
        self.node("Gather", &format!("{}/gather", x.name), &[&x.name, &index.name], vec![("axis", Attr::Int(0))], shape)
    }

    /// A zero tensor made at run time (`ConstantOfShape`), not stored in the file.
    pub fn zeros(&mut self, hint: &str, shape: &[usize]) -> V {
        let s = self.ints(&format!("{hint}/shape"), &shape.iter().map(|&d| d as i64).collect::<Vec<_>>());
        let value = f32_tensor("value", &[1], &[0.0]);
        self.node("ConstantOfShape", hint, &[&s.name], vec![("value", Attr::Tensor(value))], shape.to_vec())
    }
}
