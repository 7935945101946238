"""The report's tables: the paper's Table 1 for a fold, next to the paper's CV on real SPEED."""

from __future__ import annotations

# Chen et al. 2019, 6-fold CV on the SPEED training set (Table 1 and §4).
PAPER_CV = {
    "iou_mean": 0.9534,
    "iou_median": 0.9634,
    "E_R_deg_mean": 0.7277,
    "E_R_deg_median": 0.5214,
    "E_T_m_mean": 0.0359,
    "E_T_m_median": 0.0147,
    "t_abs_m_mean": [0.0040, 0.0040, 0.0346],
    "t_abs_m_median": [0.0031, 0.0030, 0.0134],
    "S_init": 0.0167,
    "S": 0.0117,
    "outliers_per_image": 0.7,
}


def _f(x, digits: int = 4) -> str:
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_f(v, digits) for v in x) + "]"
    if x is None:
        return "–"
    return f"{x:.{digits}f}"


def table1(metrics: dict) -> str:
    """Markdown: the paper's Table 1 rows for this fold (RANSAC init and SA-LMPE, then the
    view voters' attitude vote where it ran) and the paper's CV numbers on real SPEED."""
    det, init, ref = metrics["detection"], metrics["init"], metrics["refined"]
    # The detector's box, then (where measured) the box of the re-cropped landmarks.
    box = metrics.get("detection_refined", det)
    rows = [
        ("Mean IoU (detector / re-cropped landmarks)", det["iou_mean"], box["iou_mean"], PAPER_CV["iou_mean"]),
        ("Median IoU (detector / re-cropped landmarks)", det["iou_median"], box["iou_median"], PAPER_CV["iou_median"]),
        ("Share of images with IoU < 0.5 (detector / landmarks)", det.get("iou_below_half"), box.get("iou_below_half"), None),
        ("Mean E_R (deg)", init["E_R_deg_mean"], ref["E_R_deg_mean"], PAPER_CV["E_R_deg_mean"]),
        ("Median E_R (deg)", init["E_R_deg_median"], ref["E_R_deg_median"], PAPER_CV["E_R_deg_median"]),
        ("Mean E_T (m)", init["E_T_m_mean"], ref["E_T_m_mean"], PAPER_CV["E_T_m_mean"]),
        ("Median E_T (m)", init["E_T_m_median"], ref["E_T_m_median"], PAPER_CV["E_T_m_median"]),
        ("Mean abs(t* - t) (m)", init["t_abs_m_mean"], ref["t_abs_m_mean"], PAPER_CV["t_abs_m_mean"]),
        ("Median abs(t* - t) (m)", init["t_abs_m_median"], ref["t_abs_m_median"], PAPER_CV["t_abs_m_median"]),
        ("S_R", init["S_R"], ref["S_R"], None),
        ("S_T", init["S_T"], ref["S_T"], None),
        ("S (KPEC)", init["S"], ref["S"], PAPER_CV["S"]),
        ("Outliers SA-LMPE removed per image", None, metrics.get("outliers_per_image"), PAPER_CV["outliers_per_image"]),
        ("Points the pose leaves out per image (RANSAC's and SA-LMPE's)", None, metrics.get("excluded_per_image"), None),
    ]
    lines = [
        f"| metric | RANSAC init | {'SA-LMPE, then the vote' if metrics.get('vote') else 'SA-LMPE'} | paper, CV on real SPEED |",
        "| --- | --- | --- | --- |",
    ]
    for name, a, b, paper in rows:
        lines.append(f"| {name} | {_f(a)} | {_f(b)} | {_f(paper)} |")
    lines.append("")
    lines.append(f"The paper's S before SA-LMPE was {PAPER_CV['S_init']}.")
    return "\n".join(lines)


def box_line(metrics: dict) -> str:
    """The boxes' IoU with the ground truth's at each step: the detector's top box, the box
    the landmark net's check chose (where it ran), the re-cropped landmarks' box."""
    def iou(d: dict) -> str:
        return f"{d['iou_mean']:.3f} / {d['iou_median']:.3f} ({100 * d['iou_below_half']:.1f}% under 0.5)"

    parts = [f"the detector's top box {iou(metrics['detection'])}"]
    if "detection_checked" in metrics:
        parts.append(f"after the landmark net's check ({metrics.get('boxes_switched', 0)} switched) "
                     f"{iou(metrics['detection_checked'])}")
    if "detection_refined" in metrics:
        parts.append(f"the re-cropped landmarks' box {iou(metrics['detection_refined'])}")
    return "Box IoU with the ground truth's, mean / median: " + "; ".join(parts) + "."


def landmark_line(metrics: dict) -> str:
    lm = metrics["landmarks"]
    line = f"Landmark error on the held-out fold: mean {lm['err_px_mean']:.2f} px, median {lm['err_px_median']:.2f} px"
    chosen = metrics.get("landmarks_chosen")
    if chosen and chosen != lm:
        line += f"; of the candidates RANSAC chose: mean {chosen['err_px_mean']:.2f} px, median {chosen['err_px_median']:.2f} px"
    return line + "."


def per_fold_table(per_fold: list[dict]) -> str:
    """Markdown: one row per fold of a cross-validation (its metrics.json), the spread behind
    the pooled numbers."""
    def iou(d: dict | None) -> str:
        return "–" if d is None else f"{d['iou_mean']:.3f} ({100 * d['iou_below_half']:.1f}%)"

    lines = [
        "| fold | images | top box IoU (under 0.5) | checked box IoU (under 0.5) | mean S, RANSAC → refined "
        "| median S | median E_R (deg) | invalid poses | voted | stages (min) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m in per_fold:
        lines.append(
            f"| {m['fold']} | {m['n_images']} | {iou(m['detection'])} | {iou(m.get('detection_checked'))} "
            f"| {m['init']['S']:.4f} → {m['refined']['S']:.4f} | {m['refined']['S_median']:.4f} "
            f"| {m['refined']['E_R_deg_median']:.2f} | {m['invalid_poses']} | {m.get('voted', 0)} "
            f"| {sum(m['timings_s'].values()) / 60:.1f} |"
        )
    return "\n".join(lines)


def timings_table(timings: dict[str, float]) -> str:
    lines = ["| stage | seconds |", "| --- | --- |"]
    lines += [f"| {k} | {v:.1f} |" for k, v in timings.items()]
    lines.append(f"| total | {sum(timings.values()):.1f} |")
    return "\n".join(lines)
