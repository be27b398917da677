//! Runs whole frames of a deploy file at a precision, for profilers:
//! `cargo run --release -p bdc-occ --example frame_profile -- model.bdc bf16 3`
//! (`perf record -g target/release/examples/frame_profile model.bdc bf16 3`). A fourth argument
//! `resnet` runs only the image backbone on the six cameras, as the frame does; `neck` the
//! image neck module by module on random features of the backbone's output shapes; `bev` the
//! BEV part layer by layer.
fn main() -> anyhow::Result<()> {
    // The allocator settings of the engine-only commands (`bench`, `infer`), so that a profile
    // shows the frames they run (without them every large block is a fresh mapping).
    bdc_occ::alloc::large_blocks_to_system();
    let args: Vec<String> = std::env::args().collect();
    let model = args.get(1).map_or("model.bdc", |s| s);
    let precision = bdc_engine::fconv::Precision::parse(args.get(2).map_or("f32", |s| s)).ok_or_else(|| anyhow::anyhow!("f32 or bf16"))?;
    let frames: usize = args.get(3).map_or(Ok(3), |s| s.parse())?;
    precision.set().map_err(anyhow::Error::msg)?;
    let d = bdc_occ::deploy::Deployed::load(std::path::Path::new(model))?;
    let [h, w] = d.network.input_size;
    let plan = d.plan(&bdc_occ::bench::rig(1, [h, w]))?;
    let imgs: Vec<f32> = (0..6 * 3 * h * w).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    if args.get(4).is_some_and(|a| a == "resnet") {
        let cams: Vec<bdc_engine::Tensor> =
            (0..6).map(|c| bdc_engine::Tensor::from_vec(1, h, w, 3, imgs[c * 3 * h * w..(c + 1) * 3 * h * w].to_vec())).collect();
        for f in 0..frames {
            let t = std::time::Instant::now();
            let _ = d.network.img_backbone.forward_images(bdc_engine::Isa::current(), 6, &|c| cams[c].clone());
            println!("resnet {f}: {:.0} ms ({})", t.elapsed().as_secs_f64() * 1e3, precision.name());
        }
        return Ok(());
    }
    if args.get(4).is_some_and(|a| a == "neck") {
        let net = &d.network;
        let isa = bdc_engine::Isa::current();
        let (fh, fw) = (h / 16, w / 16);
        // The backbone's outputs the neck reads: stride 16 and 32, 1024 and 2048 channels
        // (ResNet-50's stages 3 and 4).
        let feats: Vec<bdc_engine::Tensor> = [(fh, fw, 1024), (fh / 2, fw / 2, 2048)]
            .iter()
            .map(|&(fh, fw, c)| {
                bdc_engine::Tensor::from_vec(6, fh, fw, c, (0..6 * fh * fw * c).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect())
            })
            .collect();
        for pass in 0..frames.max(2) {
            println!("pass {pass}");
            if let bdc_engine::net::ImgNeck::Binary { laterals, .. } = &net.img_neck {
                for (level, (chain, f)) in laterals.iter().zip(&feats).enumerate() {
                    let mut x = f.clone();
                    for (i, m) in chain.iter().enumerate() {
                        let t = std::time::Instant::now();
                        let y = m.forward(isa, &x);
                        println!(
                            "{:>8.1} ms  lateral {level}.{i}: {}x{}x{}x{} -> {}",
                            t.elapsed().as_secs_f64() * 1e3,
                            x.n,
                            x.h,
                            x.w,
                            x.c,
                            y.c
                        );
                        x = y;
                    }
                }
            }
            let t = std::time::Instant::now();
            let _ = net.img_neck.forward(isa, &feats);
            println!("{:>8.1} ms  whole image neck", t.elapsed().as_secs_f64() * 1e3);
        }
        return Ok(());
    }
    if args.get(4).is_some_and(|a| a == "bev") {
        // The BEV part layer by layer, on a random BEV map of the network's size.
        let net = &d.network;
        let isa = bdc_engine::Isa::current();
        let c = net.view_transformer.out_channels;
        let [bw, bh, _] = net.view_transformer.grid;
        let bev = bdc_engine::Tensor::from_vec(1, bh, bw, c, (0..bh * bw * c).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect());
        let time = |what: String, f: &mut dyn FnMut() -> bdc_engine::Tensor| {
            let t = std::time::Instant::now();
            let out = f();
            println!("{:>8.1} ms  {what} -> {}x{}x{}", t.elapsed().as_secs_f64() * 1e3, out.h, out.w, out.c);
            out
        };
        // Twice: the first pass also makes each conv's bf16 weight copy and meets cold weights.
        for pass in 0..2 {
            println!("pass {pass}");
            let bev = bev.clone();
            let mut h = bev;
            let mut stages = Vec::new();
            for (i, stage) in net.bev_backbone.iter().enumerate() {
                h = time(format!("BEV backbone stage {i}"), &mut || stage.iter().fold(h.clone(), |x, b| b.forward(isa, &x)));
                stages.push(h.clone());
            }
            let neck = &net.bev_neck;
            let mut up = stages[stages.len() - 1].clone();
            for (i, u) in neck.up.iter().enumerate() {
                up = time(format!("neck up {i}"), &mut || u.forward(isa, &up));
            }
            let mut x = bdc_engine::ops::concat(&stages[0], &up);
            for (i, l) in neck.conv.iter().chain(&neck.up2).enumerate() {
                let name = match l {
                    bdc_engine::net::NeckLayer::Conv { conv, .. } => {
                        format!("neck {i}: float conv {}x{} {}->{}", conv.k, conv.k, conv.ci, conv.co)
                    }
                    bdc_engine::net::NeckLayer::Module(_) => format!("neck {i}: binary module"),
                    bdc_engine::net::NeckLayer::Upsample2 => format!("neck {i}: upsample"),
                };
                x = time(name, &mut || bdc_engine::net::run_neck_layer(isa, l, x.clone()));
            }
            let t = std::time::Instant::now();
            let _ = net.head.forward(isa, &x);
            println!("{:>8.1} ms  head", t.elapsed().as_secs_f64() * 1e3);
            // The head's two parts apart: its final conv (a BDC unit in BDC-T), then the MLP with
            // the logits' transposition.
            let f = time("head final conv".into(), &mut || match &net.head.final_conv {
                bdc_engine::net::FinalConv::Float(c) => {
                    c.forward(isa.kernels(), &x, bdc_engine::fconv::Epilogue { residual: None, relu: true })
                }
                bdc_engine::net::FinalConv::Binary(m) => m.forward(isa, &x),
            });
            let head = &net.head;
            let t = std::time::Instant::now();
            for y0 in (0..f.h).step_by(16) {
                let rows = 16.min(f.h - y0);
                let block = bdc_engine::Tensor::from_vec(1, rows, f.w, f.c, f.data[y0 * f.w * f.c..(y0 + rows) * f.w * f.c].to_vec());
                let h = head.hidden.forward_then(isa.kernels(), &block, Default::default(), &|_, r| bdc_engine::ops::softplus_slice(r));
                std::hint::black_box(head.out.forward(isa.kernels(), &h, Default::default()));
            }
            println!("{:>8.1} ms  head MLP (without the logits' transposition)", t.elapsed().as_secs_f64() * 1e3);
        }
        return Ok(());
    }
    for f in 0..frames {
        let t = std::time::Instant::now();
        d.run(bdc_engine::Isa::current(), &imgs, &plan)?;
        println!("frame {f}: {:.0} ms ({})", t.elapsed().as_secs_f64() * 1e3, precision.name());
    }
    Ok(())
}
