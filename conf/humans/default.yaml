known: true
n_unknown: 16
distribution: beta
temperature: 0.5
responsive: true
