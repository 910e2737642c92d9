suite: defaults.yaml
scenarios:
- four_way_priority
- four_way_signalized
