"""What the blur gain gives back: a part's verification crop from a sharp split and from its blurred copy, with the
Canny edges of each, and those of the blurred crop with the gain (``blur_reference``) and, with ``--deblur-nsr``, with a
round blur deconvolved instead (``deblur_nsr``).

    python scripts/plot_blur_edges.py --data /work/data/acc --split test --blurred test_defocus1 \
        --instances 000003/000001/0 000010/000002/1 --reference 0.5 --out docs/images/accuracy/blur_edges_s31.png

An instance is SCENE/IMAGE/INDEX (INDEX: the instance's place among the image's loaded instances). Each row: the sharp
crop, its edges, the blurred crop, its edges as before, its edges with the gain; the titles give the crop's measured
blur in image px and the gain.

    python scripts/plot_blur_edges.py --data /work/data/acc --split test --blurred test_defocus --deblur-nsr 0.001 \
        --instances 000003/000001/0 --out docs/images/accuracy/deblur_edges_s32.png
"""

from __future__ import annotations

import argparse


def main(argv: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from kspecpose.atomic import atomic_write
    from kspecpose.coarse.verify import VerifySettings
    from kspecpose.data.bop import BopDataset
    from kspecpose.edges import blur_gain, estimate_blur, image_edges
    from kspecpose.geometry import crop_and_resize, crop_scale, square_box

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--blurred", required=True, help="the blurred copy of --split (scripts/degrade_split.py)")
    p.add_argument("--instances", nargs="+", required=True, help="SCENE/IMAGE/INDEX")
    p.add_argument("--reference", type=float, default=0.5, help="blur_reference, px")
    p.add_argument("--deblur-nsr", type=float, default=0.0, help="deblur_nsr: a sixth column with a round blur deconvolved (0: none)")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    cols = 6 if a.deblur_nsr > 0 else 5
    st = VerifySettings()
    S = int(st.crop_size)
    sharp_ds, soft_ds = BopDataset(a.data, a.split), BopDataset(a.data, a.blurred)
    index = {(int(s), int(i)): k for k, (s, i) in enumerate(sharp_ds.items)}
    fig, axes = plt.subplots(len(a.instances), cols, figsize=(2.5 * cols, 2.6 * len(a.instances)), squeeze=False)
    for row, spec in enumerate(a.instances):
        try:
            scene, im, g = (int(x) for x in spec.split("/"))
        except ValueError:
            p.error(f"--instances: expected SCENE/IMAGE/INDEX, got {spec!r}")
        if (scene, im) not in index:
            p.error(f"--instances {spec}: no image {scene}/{im} in {a.data}/{a.split}")
        k = index[(scene, im)]
        sharp, soft = sharp_ds[k], soft_ds[k]
        if not 0 <= g < sharp.num_instances:
            p.error(f"--instances {spec}: the image has {sharp.num_instances} instances")
        cb = square_box(sharp.bbox_visib[g : g + 1].float(), st.pad)
        scale = crop_scale(cb, S)
        crops = [crop_and_resize(x.image[None].float(), cb, S) for x in (sharp, soft)]
        shown = [crops[0], image_edges(crops[0], min_brightness=st.min_brightness), crops[1],
                 image_edges(crops[1], min_brightness=st.min_brightness),
                 image_edges(crops[1], min_brightness=st.min_brightness, blur_reference=a.reference, scale=scale)]
        blur = [float(estimate_blur(c, image_edges(c, min_brightness=st.min_brightness))[0] / scale[0]) for c in crops]
        gain = float(blur_gain(torch.tensor([blur[1] * float(scale[0])]), scale, a.reference))
        titles = [f"{a.split}: blur {blur[0]:.2f} px", "its edges", f"{a.blurred}: blur {blur[1]:.2f} px",
                  "its edges", f"with the gain x{gain:.2f}"]
        if a.deblur_nsr > 0:
            shown.append(image_edges(crops[1], min_brightness=st.min_brightness, blur_reference=a.reference, scale=scale,
                                     deblur_nsr=a.deblur_nsr))
            titles.append(f"deblurred (nsr {a.deblur_nsr:g})")
        for ax, img, title in zip(axes[row], shown, titles):
            ax.imshow(img[0].permute(1, 2, 0).squeeze(-1).clamp(0, 1).numpy(), cmap="gray", vmin=0, vmax=1)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
        axes[row, 0].text(-8, S / 2, spec, rotation=90, va="center", ha="right", fontsize=8)
    fig.tight_layout()
    atomic_write(a.out, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
