// nothing: this crate only names the plugin's version for cargo fetch
