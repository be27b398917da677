//! `bdc-occ cost`: the Params/OPs table of a config (spec §6).
use anyhow::Result;
use bdc_nn::burn::tensor::Device;
use bdc_nn::cost::{network_cost, Counts, NetworkCost};
use bdc_nn::net::{BevDetOcc, NetConfig};
use serde_json::{json, Value};

pub struct CostReport {
    pub name: String,
    pub cost: NetworkCost,
}

/// Builds the network of `cfg` (weights are not needed, shapes are) and counts it for one
/// sample of six cameras, as `get_flops.py` does.
pub fn report(cfg: &NetConfig) -> Result<CostReport> {
    let net = BevDetOcc::new(&cfg.model, &Device::flex())?;
    Ok(CostReport { name: cfg.name.clone(), cost: network_cost(&net, 6) })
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
    pub fn total(&self) -> Counts {
        self.cost.total()
    }

    pub fn to_json(&self) -> Value {
        let mut v = conventions(&self.total());
        let parts: serde_json::Map<String, Value> = self.cost.parts.iter().map(|(n, c)| (n.clone(), conventions(c))).collect();
        v["parts"] = Value::Object(parts);
        v["config"] = json!(self.name);
        v
    }

    pub fn table(&self) -> String {
        let mut s = format!(
            "{}\n{:<18} {:>12} {:>11} {:>12} {:>11} {:>12}\n",
            self.name, "part", "paper Par(M)", "paper OPs(G)", "true Par(M)", "true OPs(G)", "binary MACs(G)"
        );
        let row = |name: &str, c: &Counts| {
            let (pp, po) = c.paper();
            let (tp, to) = c.true_cost();
            format!("{name:<18} {pp:>12.3} {po:>11.3} {tp:>12.3} {to:>11.3} {:>12.3}\n", c.binary_macs as f64 / 1e9)
        };
        for (n, c) in &self.cost.parts {
            s += &row(n, c);
        }
        s += &row("total", &self.total());
        s
    }
}
