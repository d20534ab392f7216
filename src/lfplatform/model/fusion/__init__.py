"""model/fusion"""
