"""nbp.viz"""
