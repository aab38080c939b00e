"""How well `segment` found the face, against ground truth (raw scans of `simulate --raw`).

A segment (OUT/segments/NAME.ply) is the cleaned scan with a per-vertex `label`; the sidecar
holds every raw vertex's true label (`raw_label`) and true position (`raw_true_posed`). clean
smooths and may merge vertices, so each segment vertex takes the label of the raw vertex whose
true position is nearest (the scanner noise, a few tenths of a millimetre, is far below the
vertex spacing). Measured per scan: the face's intersection over union, and the share of the
true face within NEAR_LANDMARK_MM of a true landmark that is labelled something else (what
registration and landmarking need most).
"""

import numpy as np

from facecli.stages.cut import FACE

NEAR_LANDMARK_MM = 15.0  # the radius around the landmarks


def scan_segmentation(vertices, labels, true_positions, true_labels, landmarks,
                      near=NEAR_LANDMARK_MM):
    """One scan: vertices (n, 3) mm and labels (n,) of its segment; true_positions (r, 3) mm
    and true_labels (r,) of the raw scan's vertices; landmarks (9, 3) mm true, in the scan's
    frame. Returns {face_iou, near_landmarks_not_face, near_landmarks_count, agreement (the
    share of vertices whose label is the true one), vertices}."""
    from scipy.spatial import cKDTree

    ix = cKDTree(true_positions).query(vertices)[1]
    truth, pos = np.asarray(true_labels)[ix], np.asarray(true_positions)[ix]
    labels = np.asarray(labels)
    got, want = labels == FACE, truth == FACE
    union = int((got | want).sum())
    near_face = want & (cKDTree(landmarks).query(pos)[0] < near)
    return {"face_iou": float((got & want).sum() / union) if union else None,
            "near_landmarks_not_face": float((~got[near_face]).mean()) if near_face.any() else None,
            "near_landmarks_count": int(near_face.sum()),
            "agreement": float((labels == truth).mean()), "vertices": int(len(labels))}


def summary(per_scan):
    """{scans, per_scan, face_iou {mean, min}, near_landmarks_not_face {mean, max},
    agreement {mean, min}} of scan_segmentation results {NAME: dict} (None where none)."""
    def stat(key, worst):
        v = [s[key] for s in per_scan.values() if s[key] is not None]
        return {"mean": float(np.mean(v)) if v else None,
                worst.__name__: float(worst(v)) if v else None}

    return {"scans": sorted(per_scan), "per_scan": per_scan,
            "face_iou": stat("face_iou", min),
            "near_landmarks_not_face": stat("near_landmarks_not_face", max),
            "agreement": stat("agreement", min)}
