#!/usr/bin/env python3
"""PyTorch's own training step of FlashOcc's BEV part on one GPU: the peer for bdc-occ's GPU
training speed (issue 25, scripts/gpu_check.sh step 5).

The modules are BEVDet's / FlashOcc's as configs/flashocc-r50.toml sets them, in plain PyTorch
(no mmcv): CustomResNet (numC_input 64, channels 128/256/512, two BasicBlocks per stage, stride
2), FPN_LSS (640 -> 256, x4 then x2 upsampling) and BEVOCCHead2D (3x3 256 -> 256, predicter
256 -> 512 -> 16 * 18 with Softplus), on a (B, 64, 200, 200) BEV map, cross-entropy over the
18 classes, AdamW. Timed after warm-up with CUDA synchronisation; peak memory from
torch.cuda.max_memory_allocated.

    python3 scripts/torch_bev_step.py [--batch 2] [--steps 10] [--json out.json]
"""
import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_bn_relu(cin, cout, k=3, stride=1, relu=True):
    layers = [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride=1, downsample=None):
        super().__init__()
        self.conv1 = conv_bn_relu(cin, cout, 3, stride)
        self.conv2 = conv_bn_relu(cout, cout, 3, 1, relu=False)
        self.downsample = downsample

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(self.conv2(self.conv1(x)) + identity)


class CustomResNet(nn.Module):
    def __init__(self, cin=64, channels=(128, 256, 512), layers=(2, 2, 2), strides=(2, 2, 2)):
        super().__init__()
        stages, curr = [], cin
        for c, n, s in zip(channels, layers, strides):
            blocks = [BasicBlock(curr, c, s, nn.Conv2d(curr, c, 3, s, 1))]
            blocks += [BasicBlock(c, c) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            curr = c
        self.layers = nn.ModuleList(stages)

    def forward(self, x):
        feats = []
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return feats


class FPN_LSS(nn.Module):
    def __init__(self, cin=640, cout=256):
        super().__init__()
        self.conv = nn.Sequential(conv_bn_relu(cin, cout * 2), conv_bn_relu(cout * 2, cout * 2))
        self.up2 = nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
                                 conv_bn_relu(cout * 2, cout), nn.Conv2d(cout, cout, 1))

    def forward(self, feats):
        x2 = F.interpolate(feats[2], scale_factor=4, mode="bilinear", align_corners=True)
        return self.up2(self.conv(torch.cat([feats[0], x2], 1)))


class BEVOCCHead2D(nn.Module):
    def __init__(self, cin=256, cout=256, dz=16, classes=18):
        super().__init__()
        self.dz, self.classes = dz, classes
        self.final_conv = conv_bn_relu(cin, cout)
        self.predicter = nn.Sequential(nn.Linear(cout, cout * 2), nn.Softplus(), nn.Linear(cout * 2, dz * classes))

    def forward(self, x):
        x = self.final_conv(x).permute(0, 3, 2, 1)  # (B, W, H, C) as FlashOcc
        b, w, h, _ = x.shape
        return self.predicter(x).view(b, w, h, self.dz, self.classes)


class FlashOccBev(nn.Module):
    def __init__(self):
        super().__init__()
        self.img_bev_encoder_backbone = CustomResNet()
        self.img_bev_encoder_neck = FPN_LSS()
        self.occ_head = BEVOCCHead2D()

    def forward(self, bev):
        return self.occ_head(self.img_bev_encoder_neck(self.img_bev_encoder_backbone(bev)))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--json")
    a = p.parse_args()
    dev = torch.device("cuda")
    torch.backends.cudnn.benchmark = True
    net = FlashOccBev().to(dev).train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, weight_decay=1e-2)
    bev = torch.randn(a.batch, 64, 200, 200, device=dev)
    target = torch.randint(0, 18, (a.batch, 200, 200, 16), device=dev)

    def step():
        opt.zero_grad(set_to_none=True)
        logits = net(bev)
        loss = F.cross_entropy(logits.reshape(-1, 18), target.reshape(-1))
        loss.backward()
        opt.step()
        return loss

    for _ in range(3):
        step()
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for _ in range(a.steps):
        step()
    torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / a.steps
    r = {
        "gpu": torch.cuda.get_device_name(0),
        "torch": torch.__version__,
        "batch": a.batch,
        "s_per_step": dt,
        "samples_per_s": a.batch / dt,
        "peak_gib": torch.cuda.max_memory_allocated() / 2**30,
        "params_m": sum(p.numel() for p in net.parameters()) / 1e6,
    }
    print(json.dumps(r))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)


if __name__ == "__main__":
    main()
