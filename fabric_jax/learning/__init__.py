"""Learning models from logged interactions: supervised counts, unsupervised maximum likelihood, type fitting."""
