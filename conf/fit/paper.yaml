# preset paper: the defaults of fit/default.yaml (data/paper, 50 epochs).
data:
  root: data/paper
