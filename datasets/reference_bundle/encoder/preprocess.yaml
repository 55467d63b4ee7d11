crop_margin: 0.1
