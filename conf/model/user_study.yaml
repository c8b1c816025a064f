name: user_study
path: null
