//! The authors' PyTorch SceneMotion (KIT-MRT/future-motion, built from hptr's modules): the
//! names and shapes of its state dict, and exact maps between its tensors and ours.
//!
//! Both sides are in PyTorch's layout (linear weights [out, in]); ours are the names
//! [`crate::weights::export_safetensors`] writes. Besides the module paths, three things differ:
//! - the encoder's first layers: one `nn.Linear` over [continuous | class one-hot | position
//!   one-hot] there; a linear map of the continuous features plus two embedding tables (one
//!   row per one-hot column) here;
//! - attention: `in_proj_weight` [3H, H] and `in_proj_bias` stack the query, key and value
//!   projections there; three linear layers here;
//! - positional tables and learned tokens carry broadcast dimensions of 1 there.
//!
//! Every map copies values, so a round trip either way gives back every bit.
//!
//! The reference's configuration this covers is SceneMotion's (`ac_scene_motion.yaml`): one
//! decoder (`n_decoders: 1`), heads and anchors not per agent type, positional embeddings
//! learned per step and per node, no PointNet.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use crate::ModelConfig;
use crate::network::encoder::{AGENT_TYPES, LIGHT_STATES, MAP_CLASSES};
use scenemotion_samples::layout::{AGENT_FEATURES, GEO_FEATURES};

/// A tensor in host memory: row-major f32 values.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Tensors by name.
pub type Tensors = BTreeMap<String, HostTensor>;

/// Where the reference keeps its one motion decoder's modules.
const MOTION: &str = "motion_decoder._decoders.0.";
const PRED_HEAD: &str = "motion_decoder._decoders.0.mlp_head.mlp_pred._decoders.0.";
const CONF_HEAD: &str = "motion_decoder._decoders.0.mlp_head.mlp_conf._decoders.0.";

/// How one reference tensor is made of ours.
#[derive(Clone, Debug)]
enum Link {
    /// The same values, under another name and maybe another shape (dimensions of 1).
    Same { reference: String, reference_shape: Vec<usize>, ours: String, our_shape: Vec<usize> },
    /// Our tensors, each of `part_shape`, stacked along the first dimension (query, key, value).
    Stacked { reference: String, ours: Vec<String>, part_shape: Vec<usize> },
    /// A token MLP's first layer: [hidden, F + C + P] is our input weight [hidden, F] beside
    /// the transposed class [C, hidden] and position [P, hidden] tables.
    FirstLayer { reference: String, input: String, class: String, position: String, hidden: usize, widths: [usize; 3] },
}

impl Link {
    fn reference(&self) -> &str {
        match self {
            Link::Same { reference, .. } | Link::Stacked { reference, .. } | Link::FirstLayer { reference, .. } => {
                reference
            }
        }
    }

    fn reference_shape(&self) -> Vec<usize> {
        match self {
            Link::Same { reference_shape, .. } => reference_shape.clone(),
            Link::Stacked { ours, part_shape, .. } => {
                let mut shape = part_shape.clone();
                shape[0] *= ours.len();
                shape
            }
            Link::FirstLayer { hidden, widths, .. } => vec![*hidden, widths.iter().sum()],
        }
    }

    /// Our tensors it is made of, with their shapes.
    fn ours(&self) -> Vec<(String, Vec<usize>)> {
        match self {
            Link::Same { ours, our_shape, .. } => vec![(ours.clone(), our_shape.clone())],
            Link::Stacked { ours, part_shape, .. } => ours.iter().map(|n| (n.clone(), part_shape.clone())).collect(),
            Link::FirstLayer { input, class, position, hidden, widths, .. } => vec![
                (input.clone(), vec![*hidden, widths[0]]),
                (class.clone(), vec![widths[1], *hidden]),
                (position.clone(), vec![widths[2], *hidden]),
            ],
        }
    }

    /// The reference tensor from ours (whose shapes have been checked).
    fn reference_of(&self, ours: &Tensors) -> HostTensor {
        let shape = self.reference_shape();
        let data = match self {
            Link::Same { ours: name, .. } => ours[name].data.clone(),
            Link::Stacked { ours: names, .. } => names.iter().flat_map(|n| ours[n].data.iter().copied()).collect(),
            Link::FirstLayer { input, class, position, hidden, widths, .. } => {
                let columns = widths.iter().sum::<usize>();
                let (input, class, position) = (&ours[input].data, &ours[class].data, &ours[position].data);
                let mut data = Vec::with_capacity(hidden * columns);
                for h in 0..*hidden {
                    data.extend_from_slice(&input[h * widths[0]..(h + 1) * widths[0]]);
                    data.extend((0..widths[1]).map(|c| class[c * hidden + h]));
                    data.extend((0..widths[2]).map(|p| position[p * hidden + h]));
                }
                data
            }
        };
        HostTensor { shape, data }
    }

    /// Our tensors from the reference's (whose shape has been checked).
    fn ours_of(&self, tensor: &HostTensor, ours: &mut Tensors) {
        match self {
            Link::Same { ours: name, our_shape, .. } => {
                ours.insert(name.clone(), HostTensor { shape: our_shape.clone(), data: tensor.data.clone() });
            }
            Link::Stacked { ours: names, part_shape, .. } => {
                let size: usize = part_shape.iter().product();
                for (name, part) in names.iter().zip(tensor.data.chunks_exact(size)) {
                    ours.insert(name.clone(), HostTensor { shape: part_shape.clone(), data: part.to_vec() });
                }
            }
            Link::FirstLayer { input, class, position, hidden, widths, .. } => {
                let columns = widths.iter().sum::<usize>();
                let at = |h: usize, column: usize| tensor.data[h * columns + column];
                let input_data = (0..*hidden).flat_map(|h| (0..widths[0]).map(move |f| (h, f))).map(|(h, f)| at(h, f));
                let class_data =
                    (0..widths[1]).flat_map(|c| (0..*hidden).map(move |h| (h, c))).map(|(h, c)| at(h, widths[0] + c));
                let position_data = (0..widths[2])
                    .flat_map(|p| (0..*hidden).map(move |h| (h, p)))
                    .map(|(h, p)| at(h, widths[0] + widths[1] + p));
                ours.insert(input.clone(), HostTensor { shape: vec![*hidden, widths[0]], data: input_data.collect() });
                ours.insert(class.clone(), HostTensor { shape: vec![widths[1], *hidden], data: class_data.collect() });
                ours.insert(
                    position.clone(),
                    HostTensor { shape: vec![widths[2], *hidden], data: position_data.collect() },
                );
            }
        }
    }
}

/// Tensors that do not fit a layout: what is missing, what is not part of it, what has
/// another shape.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mismatch {
    pub missing: Vec<(String, Vec<usize>)>,
    pub extra: Vec<(String, Vec<usize>)>,
    /// (name, found, expected)
    pub wrong_shape: Vec<(String, Vec<usize>, Vec<usize>)>,
}

impl Mismatch {
    fn is_empty(&self) -> bool {
        self.missing.is_empty() && self.extra.is_empty() && self.wrong_shape.is_empty()
    }
}

/// At most this many names of each kind in a message.
const LISTED: usize = 12;

fn list<T>(f: &mut fmt::Formatter<'_>, what: &str, items: &[T], item: impl Fn(&T) -> String) -> fmt::Result {
    if items.is_empty() {
        return Ok(());
    }
    write!(f, "\n  {} {what}: ", items.len())?;
    let shown: Vec<String> = items.iter().take(LISTED).map(item).collect();
    write!(f, "{}", shown.join(", "))?;
    if items.len() > LISTED {
        write!(f, ", and {} more", items.len() - LISTED)?;
    }
    Ok(())
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "the tensors do not fit the model:")?;
        list(f, "missing", &self.missing, |(n, s)| format!("{n} {s:?}"))?;
        list(f, "not part of the model", &self.extra, |(n, s)| format!("{n} {s:?}"))?;
        list(f, "of another shape", &self.wrong_shape, |(n, found, expected)| {
            format!("{n} is {found:?}, the model's is {expected:?}")
        })
    }
}

/// Compares named tensors with the names and shapes a layout expects.
fn compare(expected: &BTreeMap<String, Vec<usize>>, found: &Tensors) -> Result<(), Mismatch> {
    let mut mismatch = Mismatch::default();
    for (name, shape) in expected {
        match found.get(name) {
            None => mismatch.missing.push((name.clone(), shape.clone())),
            Some(t) if &t.shape != shape => mismatch.wrong_shape.push((name.clone(), t.shape.clone(), shape.clone())),
            Some(_) => {}
        }
    }
    for (name, t) in found {
        if !expected.contains_key(name) {
            mismatch.extra.push((name.clone(), t.shape.clone()));
        }
    }
    if mismatch.is_empty() { Ok(()) } else { Err(mismatch) }
}

/// The reference's tensors of a model configuration, each made of ours.
#[derive(Clone, Debug)]
pub struct ReferenceLayout {
    links: Vec<Link>,
}

struct Builder<'a> {
    c: &'a ModelConfig,
    links: Vec<Link>,
}

impl Builder<'_> {
    fn same(&mut self, reference: String, reference_shape: Vec<usize>, ours: String, our_shape: Vec<usize>) {
        self.links.push(Link::Same { reference, reference_shape, ours, our_shape });
    }

    fn linear(&mut self, reference: &str, ours: &str, inputs: usize, outputs: usize) {
        self.same(
            format!("{reference}.weight"),
            vec![outputs, inputs],
            format!("{ours}.weight"),
            vec![outputs, inputs],
        );
        self.same(format!("{reference}.bias"), vec![outputs], format!("{ours}.bias"), vec![outputs]);
    }

    fn norm(&mut self, reference: &str, ours: &str) {
        let h = self.c.hidden;
        self.same(format!("{reference}.weight"), vec![h], format!("{ours}.weight"), vec![h]);
        self.same(format!("{reference}.bias"), vec![h], format!("{ours}.bias"), vec![h]);
    }

    fn attention(&mut self, reference: &str, ours: &str) {
        let h = self.c.hidden;
        let parts = |field: &str| ["query", "key", "value"].map(|p| format!("{ours}.{p}.{field}")).to_vec();
        self.links.push(Link::Stacked {
            reference: format!("{reference}.in_proj_weight"),
            ours: parts("weight"),
            part_shape: vec![h, h],
        });
        self.links.push(Link::Stacked {
            reference: format!("{reference}.in_proj_bias"),
            ours: parts("bias"),
            part_shape: vec![h],
        });
        self.same(format!("{reference}.out_proj_weight"), vec![h, h], format!("{ours}.output.weight"), vec![h, h]);
        self.same(format!("{reference}.out_proj_bias"), vec![h], format!("{ours}.output.bias"), vec![h]);
    }

    /// hptr's `TransformerCrossAttention` without its self-attention branch.
    fn cross_layer(&mut self, reference: &str, ours: &str) {
        let (h, ff) = (self.c.hidden, self.c.feed_forward);
        self.norm(&format!("{reference}.norm1"), &format!("{ours}.norm1"));
        self.norm(&format!("{reference}.norm_tgt"), &format!("{ours}.norm_kv"));
        self.attention(&format!("{reference}.attn"), &format!("{ours}.attention"));
        self.norm(&format!("{reference}.norm2"), &format!("{ours}.norm2"));
        self.linear(&format!("{reference}.linear1"), &format!("{ours}.feed_forward.fc1"), h, ff);
        self.linear(&format!("{reference}.linear2"), &format!("{ours}.feed_forward.fc2"), ff, h);
    }

    /// The same with `decoder_self_attn`.
    fn decoder_layer(&mut self, reference: &str, ours: &str) {
        self.norm(&format!("{reference}.norm_src"), &format!("{ours}.norm_self"));
        self.attention(&format!("{reference}.attn_src"), &format!("{ours}.self_attention"));
        self.cross_layer(reference, &format!("{ours}.cross"));
    }

    /// hptr's `MLP` of three layers: `fc_layers` 0, 2 and 4 (ReLUs between them).
    fn mlp(&mut self, reference: &str, ours: [&str; 3], widths: [usize; 4]) {
        for (i, our) in ours.iter().enumerate() {
            self.linear(&format!("{reference}fc_layers.{}", 2 * i), our, widths[i], widths[i + 1]);
        }
    }

    fn token_mlp(&mut self, reference: &str, ours: &str, features: usize, classes: usize, positions: usize) {
        let h = self.c.hidden;
        self.links.push(Link::FirstLayer {
            reference: format!("local_encoder.{reference}.fc_layers.0.weight"),
            input: format!("encoder.{ours}.input.weight"),
            class: format!("encoder.{ours}.class.weight"),
            position: format!("encoder.{ours}.position.weight"),
            hidden: h,
            widths: [features, classes, positions],
        });
        self.same(
            format!("local_encoder.{reference}.fc_layers.0.bias"),
            vec![h],
            format!("encoder.{ours}.input.bias"),
            vec![h],
        );
        for (index, our) in [(2, "hidden1"), (4, "hidden2")] {
            self.linear(
                &format!("local_encoder.{reference}.fc_layers.{index}"),
                &format!("encoder.{ours}.{our}"),
                h,
                h,
            );
        }
    }
}

impl ReferenceLayout {
    pub fn new(c: &ModelConfig) -> Self {
        let mut b = Builder { c, links: Vec::new() };
        let (h, t, k) = (c.hidden, c.history, c.nodes);
        b.token_mlp("fc_target", "focal", AGENT_FEATURES, AGENT_TYPES, t);
        b.token_mlp("fc_other", "other", AGENT_FEATURES, AGENT_TYPES, t);
        b.token_mlp("fc_tl", "light", GEO_FEATURES, LIGHT_STATES, t);
        b.token_mlp("fc_map", "map", GEO_FEATURES, MAP_CLASSES, k);
        // The reference adds these to tokens laid out [view, (agent), step, H],
        // [view, step, light, H] and [view, polyline, node, H].
        for (reference, shape, ours, rows) in [
            ("pe_target", vec![1, t, h], "focal_position", t),
            ("pe_other", vec![1, 1, t, h], "other_position", t),
            ("pe_tl", vec![1, t, 1, h], "light_position", t),
            ("pe_map", vec![1, 1, k, h], "map_position", k),
        ] {
            b.same(format!("local_encoder.{reference}"), shape, format!("encoder.{ours}"), vec![rows, h]);
        }
        b.linear("to_ref_pos_emb", "ref_pos", 2, h);
        b.linear("to_ref_rot_emb", "ref_rot", 4, h);
        b.same(
            "reduction_decoder.learned_embs.anchors".into(),
            vec![1, c.red_tokens, h],
            "red_tokens".into(),
            vec![c.red_tokens, h],
        );
        for i in 0..c.reduction_layers {
            b.decoder_layer(&format!("reduction_decoder.decoder.layers.{i}"), &format!("reduction.{i}"));
        }
        for i in 0..c.context_layers {
            b.cross_layer(&format!("latent_context_module.layers.{i}"), &format!("context.{i}"));
        }
        b.same(format!("{MOTION}anchors.anchors"), vec![1, c.modes, h], "anchors".into(), vec![c.modes, h]);
        for i in 0..c.motion_layers {
            b.decoder_layer(&format!("{MOTION}tf_anchor.layers.{i}"), &format!("motion.{i}"));
        }
        let hh = c.head_hidden;
        b.mlp(PRED_HEAD, ["pred.fc1", "pred.fc2", "pred.fc3"], [h, hh, hh, c.future * 5]);
        b.mlp(CONF_HEAD, ["conf.fc1", "conf.fc2", "conf.fc3"], [h, hh, hh, 1]);
        ReferenceLayout { links: b.links }
    }

    /// The reference's tensor names and shapes.
    pub fn reference_shapes(&self) -> BTreeMap<String, Vec<usize>> {
        self.links.iter().map(|l| (l.reference().to_owned(), l.reference_shape())).collect()
    }

    /// Our tensor names and shapes (PyTorch layout), in the order the reference's are made
    /// of them (a name listed twice would be a tensor used twice).
    pub fn our_shapes(&self) -> Vec<(String, Vec<usize>)> {
        self.links.iter().flat_map(Link::ours).collect()
    }

    /// Our tensors (all of the model's, PyTorch layout) under the reference's names.
    pub fn to_reference(&self, ours: &Tensors) -> Result<Tensors, Mismatch> {
        compare(&self.our_shapes().into_iter().collect(), ours)?;
        Ok(self.links.iter().map(|l| (l.reference().to_owned(), l.reference_of(ours))).collect())
    }

    /// The reference's tensors (all of them, none besides) under our names.
    pub fn from_reference(&self, reference: &Tensors) -> Result<Tensors, Mismatch> {
        compare(&self.reference_shapes(), reference)?;
        let mut ours = Tensors::new();
        for link in &self.links {
            link.ours_of(&reference[link.reference()], &mut ours);
        }
        Ok(ours)
    }
}

/// The configuration whose layout the reference's tensors fit exactly, if there is one:
/// every size read off the shapes. What the weights do not fix (heads, dropout, token counts,
/// views per scene) comes from `base`.
pub fn infer_config(reference: &Tensors, base: &ModelConfig) -> Option<ModelConfig> {
    let dim = |name: &str, axis: usize| reference.get(name).and_then(|t| t.shape.get(axis).copied());
    let layers = |prefix: &str| {
        let indices: BTreeSet<usize> = reference
            .keys()
            .filter_map(|n| n.strip_prefix(prefix))
            .filter_map(|rest| rest.split('.').next()?.parse().ok())
            .collect();
        indices.last().map_or(0, |last| last + 1)
    };
    let feed_forward = ["reduction_decoder.decoder.layers.0", "latent_context_module.layers.0"]
        .into_iter()
        .map(String::from)
        .chain(std::iter::once(format!("{MOTION}tf_anchor.layers.0")))
        .find_map(|layer| dim(&format!("{layer}.linear1.weight"), 0))?;
    let outputs = dim(&format!("{PRED_HEAD}fc_layers.4.weight"), 0)?;
    if !outputs.is_multiple_of(5) {
        return None;
    }
    let config = ModelConfig {
        hidden: dim("to_ref_pos_emb.weight", 0)?,
        feed_forward,
        history: dim("local_encoder.pe_target", 1)?,
        nodes: dim("local_encoder.pe_map", 2)?,
        red_tokens: dim("reduction_decoder.learned_embs.anchors", 1)?,
        reduction_layers: layers("reduction_decoder.decoder.layers."),
        context_layers: layers("latent_context_module.layers."),
        motion_layers: layers(&format!("{MOTION}tf_anchor.layers.")),
        modes: dim(&format!("{MOTION}anchors.anchors"), 1)?,
        future: outputs / 5,
        head_hidden: dim(&format!("{PRED_HEAD}fc_layers.0.weight"), 0)?,
        ..base.clone()
    };
    config.check().ok()?;
    compare(&ReferenceLayout::new(&config).reference_shapes(), reference).ok()?;
    Some(config)
}

/// What in a reference state dict says that its model was configured in a way scenemotion
/// does not build (and so no configuration of ours fits it).
pub fn unsupported_variants(reference: &Tensors) -> Vec<&'static str> {
    let any = |needle: &str| reference.keys().any(|n| n.contains(needle));
    let mut found = Vec::new();
    if any("motion_decoder.params_decoders.") || any("motion_decoder._decoders.1.") {
        found.push("an ensemble of motion decoders (n_decoders > 1)");
    }
    if reference.get(&format!("{MOTION}anchors.anchors")).is_some_and(|t| t.shape.first() == Some(&3)) {
        found.push("anchors per agent type (multi_modal_anchors.use_agent_type)");
    }
    if any("mlp_pred._decoders.1.") || any("mlp_pred.params_decoders.") {
        found.push("prediction heads per agent type (mlp_head.use_agent_type)");
    }
    if any("anchors.mlp_anchor.") {
        found.push("a learned mode embedding (multi_modal_anchors.mode_emb: linear or mlp)");
    }
    if any("local_encoder.point_net_") {
        found.push("PointNet encoders (local_encoder.use_point_net)");
    }
    if !reference.contains_key("to_ref_pos_emb.weight")
        && !reference.contains_key("latent_context_module.layers.0.norm1.weight")
    {
        found
            .push("no global reference tokens and no latent context module: not SceneMotion (RedMotion or Wayformer?)");
    }
    found
}
