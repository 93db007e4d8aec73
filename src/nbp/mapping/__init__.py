"""nbp.mapping"""
