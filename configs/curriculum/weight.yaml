name: weight
eta: 1.0
epsilon: 0.05
beta: null
