"""nbp.policies"""
