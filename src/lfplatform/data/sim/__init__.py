"""data/sim"""
