"""nbp.train"""
