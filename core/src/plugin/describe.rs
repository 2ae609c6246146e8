//! A plugin's node descriptors, checked and turned into node factories.

use std::ffi::c_void;
use std::path::Path;
use std::sync::Arc;

use mvsflow_plugin_api as abi;
use mvsflow_plugin_api::ParamKind;

use super::*;

/// Validate every node descriptor of `lib` and turn it into a factory.
pub(super) fn describe(
    lib: &Arc<Library>,
    path: &Path,
    registry: &Registry,
) -> Result<Vec<PluginFactory>, PluginError> {
    let invalid = |node: Option<&str>, message: String| PluginError::Invalid {
        path: path.into(),
        node: node.map(String::from),
        message,
    };
    if let Some(builtin) = registry
        .descriptors()
        .find(|d| d.origin.is_none() && d.name.split('.').next() == Some(lib.name.as_str()))
    {
        return Err(invalid(
            None,
            format!(
                "its namespace `{}` is used by built-in nodes (`{}`); rename the plugin",
                lib.name, builtin.name
            ),
        ));
    }
    // SAFETY: the table's arrays live as long as the table.
    let descs = unsafe { array(lib.info.nodes, lib.info.node_count, "node list") }
        .map_err(|e| invalid(None, e))?;
    if descs.is_empty() {
        return Err(invalid(None, "it declares no nodes".into()));
    }
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for (i, d) in descs.iter().enumerate() {
        let local = text(d.name).map_err(|e| invalid(None, format!("node {i}: name: {e}")))?;
        if !is_identifier(&local) {
            return Err(invalid(
                None,
                format!(
                    "node {i}: `{local}` is not a valid node name (lowercase letters, digits and `_`)"
                ),
            ));
        }
        let full = format!("{}.{local}", lib.name);
        if !seen.insert(full.clone()) {
            return Err(invalid(Some(&full), "declared twice".into()));
        }
        let f = node_factory(lib, d, &full, registry).map_err(|e| invalid(Some(&full), e))?;
        out.push(f);
    }
    Ok(out)
}

pub(super) struct PortInfo {
    pub(super) name: String,
    pub(super) port: Arc<dyn TensorPort>,
    /// Outputs: index of the input whose shape this output has.
    pub(super) like: Option<usize>,
}

pub(super) struct ParamInfo {
    pub(super) name: String,
    pub(super) kind: ParamKind,
}

/// One plugin node type, ready to build instances.
pub(super) struct PluginFactory {
    pub(super) ty: Arc<NodeType>,
}

/// What a plugin node type's instances share.
pub(super) struct NodeType {
    pub(super) lib: Arc<Library>,
    pub(super) descriptor: NodeDescriptor,
    pub(super) run: abi::RunFn,
    pub(super) user_data: *const c_void,
    pub(super) inputs: Vec<PortInfo>,
    pub(super) outputs: Vec<PortInfo>,
    pub(super) params: Vec<ParamInfo>,
}

// SAFETY: `user_data` is the plugin's, handed back on every call; the ABI
// lets the host call run functions from any thread, concurrently.
unsafe impl Send for NodeType {}
unsafe impl Sync for NodeType {}

pub(super) fn node_factory(
    lib: &Arc<Library>,
    d: &abi::NodeDesc,
    full: &str,
    registry: &Registry,
) -> Result<PluginFactory, String> {
    let run = d.run.ok_or("it has no run function")?;
    let doc = text(d.doc).map_err(|e| format!("doc: {e}"))?;
    let mut descriptor = NodeDescriptor::new(full, NodeKind::Map, &doc);
    descriptor.origin = Some(lib.canonical.display().to_string());
    // SAFETY (ports and params): arrays of the table, alive as long as it.
    let ins = unsafe { array(d.inputs, d.input_count, "inputs")? };
    let outs = unsafe { array(d.outputs, d.output_count, "outputs")? };
    let mut inputs = Vec::new();
    let mut outputs = Vec::new();
    for (what, list, target) in [("input", ins, &mut inputs), ("output", outs, &mut outputs)] {
        let mut names = HashSet::new();
        for p in list {
            let name = text(p.name).map_err(|e| format!("{what} name: {e}"))?;
            if name.is_empty() || !names.insert(name.clone()) {
                return Err(format!("{what} `{name}` is empty or declared twice"));
            }
            let ty = text(p.port_type).map_err(|e| format!("{what} `{name}`: type: {e}"))?;
            let port = registry.tensor_port(&ty).ok_or_else(|| {
                let known: Vec<&str> = registry.tensor_port_names().collect();
                format!(
                    "{what} `{name}` has port type `{ty}`, which does not cross the plugin boundary (types that do: {})",
                    if known.is_empty() { "none".to_string() } else { known.join(", ") }
                )
            })?;
            let pdoc = text(p.doc).map_err(|e| format!("{what} `{name}`: doc: {e}"))?;
            let like_name = text(p.shape_like).map_err(|e| format!("{what} `{name}`: {e}"))?;
            target.push((name, port, pdoc, like_name));
        }
    }
    let mut in_infos = Vec::new();
    for (name, port, pdoc, _) in inputs {
        descriptor = descriptor.input(PortSpec::new(&name, port.port_type(), &pdoc));
        in_infos.push(PortInfo {
            name,
            port,
            like: None,
        });
    }
    let mut out_infos = Vec::new();
    for (name, port, pdoc, like_name) in outputs {
        let like = if like_name.is_empty() {
            None
        } else {
            let i = in_infos
                .iter()
                .position(|p| p.name == like_name)
                .ok_or_else(|| {
                    format!("output `{name}` takes the shape of input `{like_name}`, which does not exist")
                })?;
            if in_infos[i].port.dims().len() != port.dims().len() {
                return Err(format!(
                    "output `{name}` ({}) cannot take the shape of input `{like_name}` ({}): their ranks differ",
                    port.port_type(),
                    in_infos[i].port.port_type()
                ));
            }
            Some(i)
        };
        descriptor = descriptor.output(PortSpec::new(&name, port.port_type(), &pdoc));
        out_infos.push(PortInfo { name, port, like });
    }
    // SAFETY: as above.
    let pdescs = unsafe { array(d.params, d.param_count, "params")? };
    let mut params = Vec::new();
    for p in pdescs {
        let (spec, info) = param_spec(p)?;
        if descriptor.param_spec(&spec.name).is_some() {
            return Err(format!("parameter `{}` declared twice", spec.name));
        }
        descriptor = descriptor.param(spec);
        params.push(info);
    }
    Ok(PluginFactory {
        ty: Arc::new(NodeType {
            lib: lib.clone(),
            descriptor,
            run,
            user_data: d.user_data,
            inputs: in_infos,
            outputs: out_infos,
            params,
        }),
    })
}

pub(super) fn param_spec(p: &abi::ParamDesc) -> Result<(ParamSpec, ParamInfo), String> {
    let name = text(p.name).map_err(|e| format!("parameter name: {e}"))?;
    if !is_identifier(&name) || RESERVED_NODE_KEYS.contains(&name.as_str()) {
        return Err(format!(
            "parameter `{name}` is not a valid parameter name (or is one of the reserved keys {})",
            RESERVED_NODE_KEYS.join(", ")
        ));
    }
    let doc = text(p.doc).map_err(|e| format!("parameter `{name}`: doc: {e}"))?;
    let d = &p.default;
    let (ty, default) = match p.kind {
        ParamKind::FLOAT => (ParamType::Float, ParamValue::Float(d.float)),
        ParamKind::INT => (ParamType::Int, ParamValue::Int(d.int)),
        ParamKind::BOOL => (ParamType::Bool, ParamValue::Bool(d.boolean != 0)),
        ParamKind::STR => (
            ParamType::Str,
            ParamValue::Str(text(d.string).map_err(|e| format!("parameter `{name}`: {e}"))?),
        ),
        ParamKind(k) => return Err(format!("parameter `{name}` has unknown kind code {k}")),
    };
    let range = if p.has_range != 0 {
        // False for NaN bounds too.
        let ordered = p.min <= p.max;
        if !matches!(p.kind, ParamKind::FLOAT | ParamKind::INT) || !ordered {
            return Err(format!(
                "parameter `{name}`: a range needs a float or integer parameter and min <= max"
            ));
        }
        Some((p.min, p.max))
    } else {
        None
    };
    let required = p.required != 0;
    if let (false, Some((lo, hi))) = (required, range) {
        let x = match default {
            ParamValue::Float(x) => x,
            ParamValue::Int(i) => i as f64,
            _ => lo,
        };
        if !(lo..=hi).contains(&x) {
            return Err(format!(
                "parameter `{name}`: default {x} is outside its range [{lo}, {hi}]"
            ));
        }
    }
    let spec = ParamSpec {
        name: name.clone(),
        ty,
        default: (!required).then_some(default),
        range,
        doc,
    };
    Ok((spec, ParamInfo { name, kind: p.kind }))
}

impl NodeFactory for PluginFactory {
    fn descriptor(&self) -> NodeDescriptor {
        self.ty.descriptor.clone()
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let values = self
            .ty
            .params
            .iter()
            .map(|p| {
                Ok(match p.kind {
                    ParamKind::FLOAT => Owned::Float(params.float(&p.name)?),
                    ParamKind::INT => Owned::Int(params.int(&p.name)?),
                    ParamKind::BOOL => Owned::Bool(params.bool(&p.name)?),
                    _ => Owned::Str(params.str(&p.name)?.to_string()),
                })
            })
            .collect::<Result<Vec<_>, NodeError>>()?;
        Ok(NodeImpl::Map(Box::new(PluginNode {
            ty: self.ty.clone(),
            params: values,
        })))
    }
}
