"""nbp.eval"""
