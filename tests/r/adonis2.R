# The reference numbers of tests/test_stats.py::test_the_numbers_equal_vegan_adonis2: R's
# vegan::adonis2 (by = "terms", method = "euclidean", type I sums of squares) on the committed
# data set (tests/r/make_vegan_data.py), written to tests/fixtures/stats/vegan_adonis2.json.
#
#     Rscript tests/r/adonis2.R        (from the repository's root; Debian: r-cran-vegan)
library(vegan)
library(jsonlite)
dir <- "tests/fixtures/stats"
Y <- as.matrix(read.csv(file.path(dir, "vegan_Y.csv")))
cov <- read.csv(file.path(dir, "vegan_covariates.csv"), stringsAsFactors = TRUE)
formula <- "~ sex + age * site"
set.seed(1)
fit <- adonis2(as.formula(paste("Y", formula)), data = cov, by = "terms",
               method = "euclidean", permutations = 99)
k <- nrow(fit) - 2
out <- list(formula = formula, vegan = as.character(packageVersion("vegan")),
            terms = rownames(fit)[1:k], df = fit$Df[1:k], SS = fit$SumOfSqs[1:k],
            R2 = fit$R2[1:k], F = fit$F[1:k], residual_SS = fit$SumOfSqs[k + 1],
            total_SS = fit$SumOfSqs[k + 2])
writeLines(toJSON(out, digits = NA, auto_unbox = TRUE, pretty = TRUE),
           file.path(dir, "vegan_adonis2.json"))
print(fit)
