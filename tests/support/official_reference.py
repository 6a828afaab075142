"""An independent re-implementation of the released Stereo R-CNN forward pass (test time), for the
parity tests of model/official/.

Written from HKUST-Aerial-Robotics/Stereo-RCNN (lib/model/stereo_rcnn/{resnet,stereo_rcnn}.py,
lib/model/rpn/{stereo_rpn,proposal_layer,generate_anchors,bbox_transform}.py,
lib/model/roi_align/src/roi_align_kernel.cu, lib/model/nms/nms_cpu.py, test_net.py) with plain
torch/numpy ops and the release's module names; it shares no code with model/official/. Widths
are parameters so that the tests can run a narrow network with the release's structure.
"""

from __future__ import annotations


import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

PIXEL_MEANS_BGR = np.array([102.9801, 115.9465, 122.7717])
FPN_ANCHOR_SCALES = [32, 64, 128, 256, 512]
FPN_FEAT_STRIDES = [4, 8, 16, 32, 64]
ANCHOR_RATIOS = [0.5, 1, 2]
BBOX_STDS = (0.1, 0.1, 0.2, 0.2)
DIM_MEANS = (1.6, 1.5, 4.0, 0.0, 0.0)
DIM_STDS = (0.5, 0.5, 0.5, 0.5, 0.5)
KPTS_GRID = 28


class Bottleneck(nn.Module):
    def __init__(self, inplanes, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, kernel_size=1, stride=stride, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, kernel_size=1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU()
        self.downsample = downsample

    def forward(self, x):
        residual = x
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        if self.downsample is not None:
            residual = self.downsample(x)
        return self.relu(out + residual)


class ResNet(nn.Module):
    def __init__(self, width=64, layers=(3, 4, 23, 3)):
        super().__init__()
        self.inplanes = width
        self.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU()
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=0, ceil_mode=True)
        self.layer1 = self._make_layer(width, layers[0])
        self.layer2 = self._make_layer(width * 2, layers[1], stride=2)
        self.layer3 = self._make_layer(width * 4, layers[2], stride=2)
        self.layer4 = self._make_layer(width * 8, layers[3], stride=2)

    def _make_layer(self, planes, blocks, stride=1):
        downsample = None
        if stride != 1 or self.inplanes != planes * 4:
            downsample = nn.Sequential(nn.Conv2d(self.inplanes, planes * 4, kernel_size=1, stride=stride, bias=False),
                                       nn.BatchNorm2d(planes * 4))
        layers = [Bottleneck(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * 4
        for _ in range(1, blocks):
            layers.append(Bottleneck(self.inplanes, planes))
        return nn.Sequential(*layers)


class ReleaseStereoRCNN(nn.Module):
    """``resnet(_StereoRCNN)`` of the release at test time (2 classes), widths as parameters."""

    def __init__(self, width=64, fpn=256, rpn=512, top=2048, kpts=256):
        super().__init__()
        r = ResNet(width)
        c2, c3, c4, c5 = width * 4, width * 8, width * 16, width * 32
        self.RCNN_layer0 = nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool)
        self.RCNN_layer1 = nn.Sequential(r.layer1)
        self.RCNN_layer2 = nn.Sequential(r.layer2)
        self.RCNN_layer3 = nn.Sequential(r.layer3)
        self.RCNN_layer4 = nn.Sequential(r.layer4)
        self.RCNN_toplayer = nn.Conv2d(c5, fpn, kernel_size=1, stride=1, padding=0)
        self.RCNN_smooth1 = nn.Conv2d(fpn, fpn, kernel_size=3, stride=1, padding=1)
        self.RCNN_smooth2 = nn.Conv2d(fpn, fpn, kernel_size=3, stride=1, padding=1)
        self.RCNN_smooth3 = nn.Conv2d(fpn, fpn, kernel_size=3, stride=1, padding=1)
        self.RCNN_latlayer1 = nn.Conv2d(c4, fpn, kernel_size=1, stride=1, padding=0)
        self.RCNN_latlayer2 = nn.Conv2d(c3, fpn, kernel_size=1, stride=1, padding=0)
        self.RCNN_latlayer3 = nn.Conv2d(c2, fpn, kernel_size=1, stride=1, padding=0)
        self.maxpool2d = nn.MaxPool2d(1, stride=2)
        self.RCNN_rpn = nn.Module()
        self.RCNN_rpn.RPN_Conv = nn.Conv2d(fpn, rpn, 3, 1, 1, bias=True)
        self.RCNN_rpn.RPN_cls_score = nn.Conv2d(rpn * 2, 6, 1, 1, 0)
        self.RCNN_rpn.RPN_bbox_pred_left_right = nn.Conv2d(rpn * 2, 18, 1, 1, 0)
        self.RCNN_top = nn.Sequential(nn.Conv2d(2 * fpn, top, kernel_size=7, stride=7, padding=0), nn.ReLU(),
                                      nn.Dropout(p=0.2), nn.Conv2d(top, top, kernel_size=1, stride=1, padding=0),
                                      nn.ReLU(), nn.Dropout(p=0.2))
        k = []
        c = fpn
        for _ in range(6):
            k += [nn.Conv2d(c, kpts, kernel_size=3, stride=1, padding=1), nn.ReLU()]
            c = kpts
        k += [nn.ConvTranspose2d(kpts, kpts, kernel_size=2, stride=2), nn.ReLU()]
        self.RCNN_kpts = nn.Sequential(*k)
        self.RCNN_cls_score = nn.Linear(top, 2)
        self.RCNN_bbox_pred = nn.Linear(top, 12)
        self.RCNN_dim_orien_pred = nn.Linear(top, 10)
        self.kpts_class = nn.Conv2d(kpts, 6, kernel_size=1, stride=1, padding=0)

    # ---- backbone ----
    def _upsample_add(self, x, y):
        _, _, H, W = y.size()
        return F.interpolate(x, size=(H, W), mode="bilinear", align_corners=True) + y  # PyTorch 0.3 semantics

    def pyramid(self, im):
        c1 = self.RCNN_layer0(im)
        c2 = self.RCNN_layer1(c1)
        c3 = self.RCNN_layer2(c2)
        c4 = self.RCNN_layer3(c3)
        c5 = self.RCNN_layer4(c4)
        p5 = self.RCNN_toplayer(c5)
        p4 = self.RCNN_smooth1(self._upsample_add(p5, self.RCNN_latlayer1(c4)))
        p3 = self.RCNN_smooth2(self._upsample_add(p4, self.RCNN_latlayer2(c3)))
        p2 = self.RCNN_smooth3(self._upsample_add(p3, self.RCNN_latlayer3(c2)))
        p6 = self.maxpool2d(p5)
        return [p2, p3, p4, p5, p6]

    # ---- RPN (stereo_rpn.py) ----
    @staticmethod
    def reshape(x, d):
        s = x.size()
        return x.view(s[0], int(d), int(float(s[1] * s[2]) / float(d)), s[3])

    def rpn(self, maps_left, maps_right):
        probs, deltas, shapes = [], [], []
        for fl, fr in zip(maps_left, maps_right):
            b = fl.size(0)
            conv = torch.cat((F.relu(self.RCNN_rpn.RPN_Conv(fl)), F.relu(self.RCNN_rpn.RPN_Conv(fr))), 1)
            score = self.RCNN_rpn.RPN_cls_score(conv)
            prob = self.reshape(F.softmax(self.reshape(score, 2), 1), 6)
            bbox = self.RCNN_rpn.RPN_bbox_pred_left_right(conv)
            shapes.append([score.size()[2], score.size()[3]])
            probs.append(prob.permute(0, 2, 3, 1).contiguous().view(b, -1, 2))
            deltas.append(bbox.permute(0, 2, 3, 1).contiguous().view(b, -1, 6))
        return torch.cat(probs, 1), torch.cat(deltas, 1), shapes

    # ---- RoI pooling (PyramidRoI_Feat, RoIAlignAvg) ----
    def pyramid_roi_feat(self, maps, rois, im_h, pooled):
        h = rois[:, 4] - rois[:, 2] + 1
        w = rois[:, 3] - rois[:, 1] + 1
        level = torch.round(torch.log(torch.sqrt(h * w) / 224.0) + 4)
        level[level < 2] = 2
        level[level > 5] = 5
        feats, idxs = [], []
        for i, lvl in enumerate(range(2, 6)):
            if (level == lvl).sum() == 0:
                continue
            idx = (level == lvl).nonzero().view(-1)
            idxs.append(idx)
            scale = maps[i].size(2) / float(im_h)
            x = roi_align_kernel(maps[i], rois[idx], pooled + 1, pooled + 1, scale)
            feats.append(F.avg_pool2d(x, kernel_size=2, stride=1))
        feat = torch.cat(feats, 0)
        _, order = torch.sort(torch.cat(idxs, 0))
        return feat[order]


def roi_align_kernel(feat, rois, ah, aw, scale):
    """ROIAlignForward of roi_align_kernel.cu (float32 arithmetic), one RoI at a time."""
    _, channels, height, width = feat.shape
    out = feat.new_zeros((rois.shape[0], channels, ah, aw))
    for n in range(rois.shape[0]):
        b = int(rois[n, 0])
        sw, sh, ew, eh = (np.float32(v) * np.float32(scale) for v in rois[n, 1:5].tolist())
        roi_w = max(np.float32(ew - sw + np.float32(1.0)), np.float32(0.0))
        roi_h = max(np.float32(eh - sh + np.float32(1.0)), np.float32(0.0))
        hh = np.arange(ah, dtype=np.float32) * np.float32(roi_h / np.float32(ah - 1.0)) + sh
        ww = np.arange(aw, dtype=np.float32) * np.float32(roi_w / np.float32(aw - 1.0)) + sw
        hs = np.minimum(np.floor(hh), height - 2).astype(np.int64)
        ws = np.minimum(np.floor(ww), width - 2).astype(np.int64)
        valid = ((hh >= 0) & (hh < height))[:, None] & ((ww >= 0) & (ww < width))[None, :]
        hr = torch.from_numpy((hh - hs).astype(np.float32))[:, None]
        wr = torch.from_numpy((ww - ws).astype(np.float32))[None, :]
        hs_c, ws_c = np.clip(hs, 0, height - 2), np.clip(ws, 0, width - 2)
        f = feat[b]
        ul = f[:, hs_c][:, :, ws_c]
        ur = f[:, hs_c][:, :, ws_c + 1]
        dl = f[:, hs_c + 1][:, :, ws_c]
        dr = f[:, hs_c + 1][:, :, ws_c + 1]
        v = ul * ((1 - hr) * (1 - wr)) + ur * ((1 - hr) * wr) + dl * (hr * (1 - wr)) + dr * (hr * wr)
        out[n] = v * torch.from_numpy(valid).to(v.dtype)
    return out


def anchors_single_pyramid(scale, ratios, shape, feature_stride):
    scales, ratios = np.meshgrid(np.array(scale), np.array(ratios))
    scales, ratios = scales.flatten(), ratios.flatten()
    heights = scales / np.sqrt(ratios)
    widths = scales * np.sqrt(ratios)
    shifts_y = np.arange(0, shape[0], 1) * feature_stride
    shifts_x = np.arange(0, shape[1], 1) * feature_stride
    shifts_x, shifts_y = np.meshgrid(shifts_x, shifts_y)
    box_widths, box_centers_x = np.meshgrid(widths, shifts_x)
    box_heights, box_centers_y = np.meshgrid(heights, shifts_y)
    centers = np.stack([box_centers_x, box_centers_y], axis=2).reshape([-1, 2])
    sizes = np.stack([box_widths, box_heights], axis=2).reshape([-1, 2])
    return np.concatenate([centers - 0.5 * sizes, centers + 0.5 * sizes], axis=1)


def bbox_transform_inv(boxes, deltas):
    widths = boxes[:, 2] - boxes[:, 0] + 1.0
    heights = boxes[:, 3] - boxes[:, 1] + 1.0
    ctr_x = boxes[:, 0] + 0.5 * widths
    ctr_y = boxes[:, 1] + 0.5 * heights
    dx, dy, dw, dh = deltas[:, 0::4], deltas[:, 1::4], deltas[:, 2::4], deltas[:, 3::4]
    pcx = dx * widths.unsqueeze(1) + ctr_x.unsqueeze(1)
    pcy = dy * heights.unsqueeze(1) + ctr_y.unsqueeze(1)
    pw = torch.exp(dw) * widths.unsqueeze(1)
    ph = torch.exp(dh) * heights.unsqueeze(1)
    out = deltas.clone()
    out[:, 0::4] = pcx - 0.5 * pw
    out[:, 1::4] = pcy - 0.5 * ph
    out[:, 2::4] = pcx + 0.5 * pw
    out[:, 3::4] = pcy + 0.5 * ph
    return out


def clip_boxes(boxes, im_h, im_w):
    boxes[:, 0::4].clamp_(0, im_w - 1)
    boxes[:, 1::4].clamp_(0, im_h - 1)
    boxes[:, 2::4].clamp_(0, im_w - 1)
    boxes[:, 3::4].clamp_(0, im_h - 1)
    return boxes


def nms_cpu(dets, thresh):
    """lib/model/nms/nms_cpu.py: greedy, "+1" areas, dets (N, 5) sorted or not (sorts itself)."""
    x1, y1, x2, y2, scores = (dets[:, i] for i in range(5))
    areas = (x2 - x1 + 1) * (y2 - y1 + 1)
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size > 0:
        i = order[0]
        keep.append(i)
        xx1 = np.maximum(x1[i], x1[order[1:]])
        yy1 = np.maximum(y1[i], y1[order[1:]])
        xx2 = np.minimum(x2[i], x2[order[1:]])
        yy2 = np.minimum(y2[i], y2[order[1:]])
        w = np.maximum(0.0, xx2 - xx1 + 1)
        h = np.maximum(0.0, yy2 - yy1 + 1)
        inter = w * h
        ovr = inter / (areas[i] + areas[order[1:]] - inter)
        order = order[np.where(ovr <= thresh)[0] + 1]
    return np.array(keep, dtype=np.int64)


@torch.no_grad()
def release_test_forward(net: ReleaseStereoRCNN, left_bgr: torch.Tensor, right_bgr: torch.Tensor,
                         pre_nms=6000, post_nms=300) -> dict:
    """The release's test pass on mean-subtracted BGR (1, 3, H, W) images; every stage's tensors."""
    im_h, im_w = left_bgr.shape[2], left_bgr.shape[3]
    out: dict = {}
    maps_l, maps_r = net.pyramid(left_bgr), net.pyramid(right_bgr)
    out["features_left"], out["features_right"] = maps_l, maps_r
    prob, deltas, shapes = net.rpn(maps_l, maps_r)
    scores = prob[:, :, 1]
    out["rpn_scores"], out["rpn_deltas"] = scores[0], deltas[0]
    # _ProposalLayer
    anchors = np.concatenate([anchors_single_pyramid(FPN_ANCHOR_SCALES[i], ANCHOR_RATIOS, shapes[i],
                                                     FPN_FEAT_STRIDES[i]) for i in range(len(shapes))], 0)
    anchors = torch.from_numpy(anchors).float()
    out["anchors"] = anchors
    d_left = deltas[0][:, :4].clone()
    d_right = deltas[0][:, :4].clone()
    d_right[:, 0] = deltas[0][:, 4]
    d_right[:, 2] = deltas[0][:, 5]
    prop_l = clip_boxes(bbox_transform_inv(anchors, d_left), im_h, im_w)
    prop_r = clip_boxes(bbox_transform_inv(anchors, d_right), im_h, im_w)
    _, order = torch.sort(scores[0], 0, True)
    if 0 < pre_nms < scores.numel():
        order = order[:pre_nms]
    prop_l, prop_r, sc = prop_l[order], prop_r[order], scores[0][order].view(-1, 1)
    keep_l = nms_cpu(torch.cat((prop_l, sc), 1).numpy(), 0.7)
    keep_r = nms_cpu(torch.cat((prop_r, sc), 1).numpy(), 0.7)
    keep = torch.from_numpy(np.intersect1d(keep_l, keep_r))[:post_nms]
    num = keep.numel()
    rois_l = torch.zeros(post_nms, 5)
    rois_r = torch.zeros(post_nms, 5)
    rois_l[:num, 1:] = prop_l[keep]
    rois_r[:num, 1:] = prop_r[keep]
    out["num_proposals"] = num
    out["rois_left"], out["rois_right"] = rois_l, rois_r
    # R-CNN head
    feat = torch.cat((net.pyramid_roi_feat(maps_l[:4], rois_l, im_h, 7),
                      net.pyramid_roi_feat(maps_r[:4], rois_r, im_h, 7)), 1)
    x = net.RCNN_top(feat).mean(3).mean(2)
    out["cls_prob"] = F.softmax(net.RCNN_cls_score(x), 1)
    out["bbox_pred"] = net.RCNN_bbox_pred(x)
    out["dim_orien"] = net.RCNN_dim_orien_pred(x)
    dense = net.kpts_class(net.RCNN_kpts(net.pyramid_roi_feat(maps_l[:4], rois_l, im_h, 14)))
    kpts_all = dense.sum(2)
    out["kpts_prob"] = F.softmax(kpts_all[:, :4, :].contiguous().view(-1, 4 * KPTS_GRID), 1)
    out["left_prob"] = F.softmax(kpts_all[:, 4, :].contiguous().view(-1, KPTS_GRID), 1)
    out["right_prob"] = F.softmax(kpts_all[:, 5, :].contiguous().view(-1, KPTS_GRID), 1)
    out["detections"] = test_net_decode(out, im_h, im_w, num)
    return out


def test_net_decode(o: dict, im_h: int, im_w: int, num: int) -> dict:
    """test_net.py for class 1 (Car) on the first ``num`` (non-padded) RoIs, network pixels."""
    rl, rr = o["rois_left"][:num, 1:], o["rois_right"][:num, 1:]
    bp = o["bbox_pred"][:num]
    dl = torch.zeros(num, 8)
    dr = torch.zeros(num, 8)
    dl[:, 0::4], dl[:, 1::4], dl[:, 2::4], dl[:, 3::4] = bp[:, 0::6], bp[:, 1::6], bp[:, 2::6], bp[:, 3::6]
    dr[:, 0::4], dr[:, 1::4], dr[:, 2::4], dr[:, 3::4] = bp[:, 4::6], bp[:, 1::6], bp[:, 5::6], bp[:, 3::6]
    stds = torch.tensor(BBOX_STDS).repeat(2)
    dl, dr = dl * stds, dr * stds
    dim = o["dim_orien"][:num].view(-1, 5) * torch.tensor(DIM_STDS) + torch.tensor(DIM_MEANS)
    dim = dim.view(num, 10)
    max_prob, kd = torch.max(o["kpts_prob"][:num], 1)
    _, ld = torch.max(o["left_prob"][:num], 1)
    _, rd = torch.max(o["right_prob"][:num], 1)
    pl = clip_boxes(bbox_transform_inv(rl, dl), im_h, im_w)
    pr = clip_boxes(bbox_transform_inv(rr, dr), im_h, im_w)
    width = rl[:, 2] - rl[:, 0] + 1.0
    kd = kd.float()
    kpts_u = (kd % KPTS_GRID) * width / KPTS_GRID + rl[:, 0]
    kpts_type = torch.floor(kd / KPTS_GRID)  # int(d / grid) in box_estimator
    left_u = ld.float() * width / KPTS_GRID + rl[:, 0]
    right_u = rd.float() * width / KPTS_GRID + rl[:, 0]
    scores = o["cls_prob"][:num, 1]
    inds = torch.nonzero(scores > 0.05).view(-1)
    s = scores[inds]
    _, order = torch.sort(s, 0, True)
    sel = inds[order]
    dets = torch.cat((pl[sel][:, 4:8], s[order].unsqueeze(1)), 1)
    keep = torch.from_numpy(nms_cpu(dets.numpy(), 0.3))
    sel = sel[keep]
    d = dim[sel][:, 5:10]
    return {"scores": scores[sel], "boxes_left": pl[sel][:, 4:8], "boxes_right": pr[sel][:, 4:8],
            "dim_whl": d[:, :3], "alpha": torch.atan2(d[:, 3], d[:, 4]), "kpts_u": kpts_u[sel],
            "kpts_type": kpts_type[sel].long(), "border_u": torch.stack([left_u[sel], right_u[sel]], 1),
            "max_prob": max_prob[sel]}


def randomize(net: nn.Module, seed: int) -> dict:
    """Load random release-layout weights (model.official.importer.random_release_state: a weight
    generator, not part of the network under test) into ``net``; returns them as a state_dict."""
    from model.official.importer import random_release_state

    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items() if not k.endswith("num_batches_tracked")}
    state = random_release_state(shapes, seed)
    net.load_state_dict(state, strict=False)
    return state
