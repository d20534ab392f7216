name: none
eta: 1.0
epsilon: 0.05
beta: null            # null: derived so that alpha reaches 0.01 after anneal_fraction of training
anneal_fraction: 0.5  # the paper: alpha ~ 0 half-way through training
