"""Reference values for metrics/src/agreement.rs's tests: Wilson score intervals from statsmodels
and Spearman's rho from scipy (pip install scipy statsmodels; python tools/agreement_reference.py)."""

from scipy.stats import spearmanr
from statsmodels.stats.proportion import proportion_confint

for k, n in [(0, 10), (5, 10), (45, 50)]:
    lo, hi = proportion_confint(k, n, alpha=0.05, method="wilson")
    print(f"wilson({k}, {n}) = ({lo:.4f}, {hi:.4f})")
for a, b in [([1, 2, 3, 4], [1, 3, 2, 4]), ([0.1, 0.5, 0.5, 0.9], [1, 2, 3, 4])]:
    print(f"spearman({a}, {b}) = {spearmanr(a, b).statistic:.9f}")
