//! `bdc-occ cost`: the Params/OPs table of a config (spec §6).
use anyhow::Result;
use bdc_nn::burn::tensor::Device;
use bdc_nn::cost::{detector_cost, network_cost, network_cost_4d, Counts, NetworkCost};
use bdc_nn::net::{BevDet, BevDetOcc, BevStereo4DOcc, NetConfig};
use serde_json::{json, Value};

pub struct CostReport {
    pub name: String,
    pub cost: NetworkCost,
    /// The 4D model: its per-frame parts count twice per sample (key and previous frame) and
    /// once per streaming step.
    pub stereo: bool,
}

/// Builds the network of `cfg` (weights are not needed, shapes are) and counts it for one
/// sample of six cameras, as `get_flops.py` does.
pub fn report(cfg: &NetConfig) -> Result<CostReport> {
    if cfg.model.is_stereo() {
        let net = BevStereo4DOcc::new(&cfg.model, &Device::flex())?;
        return Ok(CostReport { name: cfg.name.clone(), cost: network_cost_4d(&net, 6), stereo: true });
    }
    if cfg.model.is_detector() {
        let net = BevDet::new(&cfg.model, &Device::flex())?;
        return Ok(CostReport { name: cfg.name.clone(), cost: detector_cost(&net, 6), stereo: false });
    }
    if cfg.model.is_voxel() {
        let net = bdc_nn::net::BevDetOcc3D::new(&cfg.model, &Device::flex())?;
        return Ok(CostReport { name: cfg.name.clone(), cost: bdc_nn::cost::voxel_cost(&net, 6), stereo: false });
    }
    let net = BevDetOcc::new(&cfg.model, &Device::flex())?;
    Ok(CostReport { name: cfg.name.clone(), cost: network_cost(&net, 6), stereo: false })
}

fn conventions(c: &Counts) -> Value {
    let (pp, po) = c.paper();
    let (tp, to) = c.true_cost();
    json!({
        "paper": {"params_m": pp, "ops_g": po},
        "true": {"params_m": tp, "ops_g": to},
        "float_macs": c.float_macs,
        "binary_macs": c.binary_macs,
        "binary_params": c.binary_params,
        "loose_params": c.loose_params,
    })
}

impl CostReport {
    /// One sample as the authors' forward runs it (for the 4D model: two frames through the
    /// per-frame parts and the stereo reference's stem + layer1).
    pub fn total(&self) -> Counts {
        if self.stereo {
            self.cost.totals_4d().0
        } else {
            self.cost.total()
        }
    }

    pub fn to_json(&self) -> Value {
        let mut v = conventions(&self.total());
        let parts: serde_json::Map<String, Value> = self.cost.parts.iter().map(|(n, c)| (n.clone(), conventions(c))).collect();
        v["parts"] = Value::Object(parts);
        v["config"] = json!(self.name);
        if self.stereo {
            v["streaming_step"] = conventions(&self.cost.totals_4d().1);
            v["counted"] = json!("total: one sample as the authors run it (key + previous frame, stereo reference stem + layer1, BEV parts once); streaming_step: one new frame with the previous frame's stereo feature and BEV cached");
        }
        v
    }

    pub fn table(&self) -> String {
        let mut s = format!(
            "{}\n{:<44} {:>12} {:>11} {:>12} {:>11} {:>12}\n",
            self.name, "part", "paper Par(M)", "paper OPs(G)", "true Par(M)", "true OPs(G)", "binary MACs(G)"
        );
        let row = |name: &str, c: &Counts| {
            let (pp, po) = c.paper();
            let (tp, to) = c.true_cost();
            format!("{name:<44} {pp:>12.3} {po:>11.3} {tp:>12.3} {to:>11.3} {:>12.3}\n", c.binary_macs as f64 / 1e9)
        };
        for (n, c) in &self.cost.parts {
            s += &row(n, c);
        }
        if self.stereo {
            s += &row("total (sample)", &self.total());
            s += &row("streaming step", &self.cost.totals_4d().1);
            s += "sample: key + previous frame through the per-frame parts, the stereo reference's stem + layer1, the BEV parts once;\nstreaming step: one new frame, the previous frame's stereo feature and BEV cached\n";
        } else {
            s += &row("total", &self.total());
        }
        s
    }
}
