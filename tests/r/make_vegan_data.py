"""Write the small simulated data set of the vegan comparison (seeded; tests/test_stats.py::
test_the_numbers_equal_vegan_adonis2): tests/fixtures/stats/vegan_Y.csv (30 faces × 120
coordinates, the paper layout, mm) and vegan_covariates.csv (name, sex, age, site).

    .venv/bin/python tests/r/make_vegan_data.py && Rscript tests/r/adonis2.R
"""

from pathlib import Path

import numpy as np

from facecli.geometry.layout import to_paper_layout
from facecli.synthetic.study import simulate_study

OUT = Path(__file__).resolve().parent.parent / "fixtures" / "stats"


def main():
    s = simulate_study(k=30, nx=8, ny=5, n_noise=0, seed=2027)
    Y = to_paper_layout(s["vertices"])
    OUT.mkdir(parents=True, exist_ok=True)
    header = ",".join(f"c{j}" for j in range(Y.shape[1]))
    np.savetxt(OUT / "vegan_Y.csv", Y, delimiter=",", header=header, comments="", fmt="%.10g")
    lines = ["name,sex,age,site"]
    for i, r in enumerate(s["covariates"]):
        lines.append(f"{r['name']},{r['sex']},{r['age']},{['zurich', 'bern', 'aarau'][i % 3]}")
    (OUT / "vegan_covariates.csv").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
